"""Generate the Python code for proto/defocus/v1/*.proto next to the .proto files (make proto)."""

import sys
from pathlib import Path

from grpc_tools import protoc

ROOT = Path(__file__).resolve().parent


def main() -> int:
    sources = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "defocus").rglob("*.proto"))
    well_known = Path(protoc.__file__).parent / "_proto"
    code = protoc.main(
        [
            "protoc",
            f"-I{ROOT}",
            f"-I{well_known}",
            f"--python_out={ROOT}",
            f"--pyi_out={ROOT}",
            f"--grpc_python_out={ROOT}",
            *sources,
        ]
    )
    if code == 0:
        for folder in {ROOT / Path(s).parent for s in sources} | {ROOT / "defocus"}:
            (folder / "__init__.py").touch()
    return code


if __name__ == "__main__":
    sys.exit(main())
