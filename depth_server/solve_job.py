"""One job's work, from a scene folder to a result folder: read the scene (``defocus_common.scene``), solve and score
it (:mod:`depth_server.solver.scene_solve`), write its result files (:mod:`depth_server.outputs.results`).

``depth-server solve``, a local worker (:mod:`depth_server.service.executors`) and a Ray actor
(:mod:`depth_server.service.ray_driver`) all run it through here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from defocus_common.files import refuse_overwrite
from defocus_common.results import RESULT_FILES
from defocus_common.scene import Scene, read_scene
from defocus_common.solve_options import SolveRequest
from depth_server.outputs.results import write_outputs
from depth_server.solver.scene_solve import SceneSolve, solve_scene


def solve_into(scene: Scene, out_dir: Path, request: SolveRequest = SolveRequest(), **kwargs: Any) -> SceneSolve:
    """Solve ``scene`` (``kwargs`` as :func:`solve_scene` takes them) and write its result files into ``out_dir``,
    unless the solve was stopped (``should_stop``), which writes nothing."""
    solved = solve_scene(scene, request, **kwargs)
    if not solved.result.stopped:
        write_outputs(out_dir, scene, solved)
    return solved


def solve_scene_dir(
    scene_dir: Path, out_dir: Path, request: SolveRequest = SolveRequest(), **kwargs: Any
) -> SceneSolve:
    """Read the scene folder ``scene_dir`` and :func:`solve_into` ``out_dir``, refused before any work where that
    folder already holds a result file."""
    scene = read_scene(scene_dir)
    refuse_overwrite(Path(out_dir), RESULT_FILES)  # before minutes of work, and again when writing
    return solve_into(scene, out_dir, request, **kwargs)
