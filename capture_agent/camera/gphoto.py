"""The libgphoto2 backend (python ``gphoto2``): a thin adapter from the camera interface to PTP widgets.

Canon EOS bodies name their controls ``aperture``, ``shutterspeed``, ``iso`` and ``imageformat``;
generic PTP cameras (and libgphoto2's virtual camera) use ``f-number``, ``shutterspeed``,
``exposureindex``. Each call is bounded: busy, I/O and timeout errors are retried a few times
with exponential backoff, after draining the camera's events so that a Canon body does not stay busy.
"""

from __future__ import annotations

import time
from typing import Any

from capture_agent.camera.base import CameraError, Choices, Exposure, Shot
from capture_agent.camera.values import parse_f_number, parse_iso, parse_shutter_s
from defocus_common.scene import FOCUS_STEPS

WIDGETS = {
    "f_number": ("aperture", "f-number", "fnumber"),
    "exposure_s": ("shutterspeed", "shutterspeed2", "exposuretime"),
    "iso": ("iso", "exposureindex"),
    "format": ("imageformat", "imagequality"),
}
PARSERS = {"f_number": parse_f_number, "exposure_s": parse_shutter_s, "iso": parse_iso}
FOCUS_DRIVE = "manualfocusdrive"
"""The tethered focus drive: Canon EOS a choice of "Near 1/2/3", "Far 1/2/3" and "None" (a move is taken when the
value changes, so it goes back to "None" after each), Nikon a signed range (negative nearer)."""
LIVE_VIEW = "viewfinder"
"""Live view on (1) and off (0): Canon EOS and Nikon bodies drive focus only in live view."""
NIKON_DRIVE_UNITS = {1: 20, 2: 200, 3: 2000}
"""A Nikon body's drive units for the step sizes 1, 2, 3 (Canon's Near/Far 1, 2, 3 are its own)."""
RETRIED = {"GP_ERROR_CAMERA_BUSY": "camera busy", "GP_ERROR_IO": "I/O error", "GP_ERROR_TIMEOUT": "timeout",
           "GP_ERROR_IO_READ": "read error", "GP_ERROR_IO_WRITE": "write error"}  # fmt: skip
"""libgphoto2's errors that a retry may clear (by their names in the gphoto2 module), as messages say them."""


def retried_codes(gp: Any) -> dict[int, str]:
    """:data:`RETRIED` by libgphoto2's error code."""
    return {getattr(gp, name): said for name, said in RETRIED.items()}


def _gp():
    try:
        import gphoto2
    except ImportError as error:
        raise CameraError(f"python gphoto2 cannot be loaded ({error}); 'pip install gphoto2'") from None
    return gphoto2


def explain(error: Exception) -> CameraError:
    """A gphoto2 error as a message a person can act on."""
    code, gp = getattr(error, "code", None), _gp()
    if code == gp.GP_ERROR_MODEL_NOT_FOUND:
        return CameraError(
            "no camera found: connect the DSLR by USB, switch it on, and check 'gphoto2 --auto-detect' lists it"
        )
    if code == gp.GP_ERROR_IO_USB_CLAIM:
        return CameraError(
            "could not claim the camera's USB device: another program holds it, usually the desktop's automounter "
            "(gvfs-gphoto2-volume-monitor); stop it ('pkill -f gvfs-gphoto2') or unmount the camera, then retry"
        )
    return CameraError(f"camera error: {error}")


class GPhotoCamera:
    """A tethered camera through libgphoto2.

    Args:
        camera: an already-created ``gphoto2.Camera`` (default: autodetect the first one and ``init`` it).
        retries: attempts after the first for a busy/I/O/timeout error; backoff_s: first wait, doubling.
        event_drain: how many pending events at most to read after a capture.
    """

    def __init__(self, camera: Any = None, *, retries: int = 4, backoff_s: float = 0.5, event_drain: int = 100) -> None:
        self._gp = _gp()
        self._retried_codes = retried_codes(self._gp)
        self.retries, self.backoff_s, self.event_drain = retries, backoff_s, event_drain
        self.retried: list[str] = []
        if camera is None:
            camera = self._gp.Camera()
            self._call(camera.init)
        self._camera = camera
        self._widget_names = self._find_widgets()

    # --- plumbing ---------------------------------------------------------------------------------

    def _call(self, fn, *args):
        attempt = 0
        while True:
            try:
                return fn(*args)
            except self._gp.GPhoto2Error as error:
                said = self._retried_codes.get(error.code)
                if said is None:
                    raise explain(error) from None
                if attempt >= self.retries:
                    raise CameraError(
                        f"camera {said} after {attempt + 1} attempts ({error}); check the USB "
                        "cable, that the body is awake and not writing to its card, then retry"
                    ) from None
                self.retried.append(f"{said} ({error.code})")
                time.sleep(self.backoff_s * 2**attempt)
                attempt += 1
                if hasattr(self, "_camera"):
                    self._drain()

    def _drain(self) -> None:
        gp = self._gp
        for _ in range(self.event_drain):
            try:
                kind, _ = self._camera.wait_for_event(10)
            except gp.GPhoto2Error:
                return
            if kind == gp.GP_EVENT_TIMEOUT:
                return

    def _config(self):
        return self._call(self._camera.get_config)

    def _walk(self, widget, out: dict[str, Any]) -> dict[str, Any]:
        for i in range(widget.count_children()):
            child = widget.get_child(i)
            if child.count_children():
                self._walk(child, out)
            else:
                out.setdefault(child.get_name(), child)
        return out

    def _find_widgets(self) -> dict[str, str]:
        leaves = self._walk(self._config(), {})
        return {key: next((n for n in names if n in leaves), None) for key, names in WIDGETS.items()}

    def _options(self, config, key: str) -> dict[float, str]:
        name = self._widget_names.get(key)
        if name is None:
            return {}
        widget = config.get_child_by_name(name)
        options = {}
        for i in range(widget.count_choices()):
            text = widget.get_choice(i)
            value = PARSERS[key](text)
            if value is not None:
                options.setdefault(value, text)
        return options

    # --- the camera interface ---------------------------------------------------------------------

    @property
    def description(self) -> str:
        try:
            model = self._camera.get_abilities().model
            port = self._camera.get_port_info().get_path()
        except self._gp.GPhoto2Error:
            return "gphoto2 camera"
        return f"{model} on {port}"

    @property
    def diffraction(self) -> bool:
        return True

    def choices(self) -> Choices:
        config = self._config()
        formats = ()
        if self._widget_names["format"] is not None:
            widget = config.get_child_by_name(self._widget_names["format"])
            formats = tuple(widget.get_choice(i) for i in range(widget.count_choices()))
        return Choices(
            f_numbers=tuple(self._options(config, "f_number")),
            exposures_s=tuple(self._options(config, "exposure_s")),
            isos=tuple(self._options(config, "iso")),
            formats=formats,
        )

    def settings(self) -> dict[str, str]:
        return {name: str(widget.get_value()) for name, widget in self._walk(self._config(), {}).items()}

    def set_raw(self) -> None:
        name = self._widget_names["format"]
        if name is None:
            return  # the body offers no format control (it writes what it writes; decoding checks)
        config = self._config()
        widget = config.get_child_by_name(name)
        choices = [widget.get_choice(i) for i in range(widget.count_choices())]
        raw = next((c for c in choices if c.strip().upper() == "RAW"), None)
        if raw is None:
            raise CameraError(f"the camera offers no plain RAW image format ({name} choices: {choices})")
        if widget.get_value() != raw:
            widget.set_value(raw)
            self._call(self._camera.set_config, config)

    def set_exposure(self, exposure: Exposure) -> Exposure:
        config = self._config()
        wanted = {"f_number": exposure.f_number, "exposure_s": exposure.exposure_s, "iso": exposure.iso}
        for key, value in wanted.items():
            name = self._widget_names[key]
            if value is None or name is None:
                if value is not None and key != "iso":
                    raise CameraError(f"the camera has no {key.replace('_', ' ')} control ({'/'.join(WIDGETS[key])})")
                continue
            options = self._options(config, key)
            match = next((text for v, text in options.items() if abs(v - value) <= 1e-6 * value), None)
            if match is None:
                raise CameraError(f"the camera does not offer {name} {value:g}")
            config.get_child_by_name(name).set_value(match)
        self._call(self._camera.set_config, config)
        return self.reported()

    def reported(self) -> Exposure:
        """The exposure the body reports now."""
        config = self._config()
        values: dict[str, float | None] = {}
        for key in ("f_number", "exposure_s", "iso"):
            name = self._widget_names[key]
            values[key] = None if name is None else PARSERS[key](str(config.get_child_by_name(name).get_value()))
        if values["f_number"] is None or values["exposure_s"] is None:
            raise CameraError(f"the camera reports no usable f-number/shutter speed ({values}); set the mode dial to M")
        return Exposure(values["f_number"], values["exposure_s"], values["iso"])

    def drive_focus(self, direction: str, steps: int) -> None:
        """One move of the focus drive (:data:`FOCUS_DRIVE`) in live view, which is turned on for it and off again;
        the lens stays where the move left it. CameraError where the body has no such control or refuses the move
        (the lens's AF/MF switch on MF, the focus at its limit, live view refused)."""
        if direction not in FOCUS_STEPS or steps not in NIKON_DRIVE_UNITS:
            raise CameraError(f"a focus move is near or far by 1–3 steps, not {direction} {steps}")
        leaves = self._walk(self._config(), {})
        if FOCUS_DRIVE not in leaves:
            raise CameraError(f"this body or lens offers no tethered focus drive (no {FOCUS_DRIVE} control)")
        live = LIVE_VIEW in leaves
        if live:
            self._set(LIVE_VIEW, 1, "live view was refused (is the body in a mode that allows it?)")
        try:
            widget = self._config().get_child_by_name(FOCUS_DRIVE)
            if widget.get_type() == self._gp.GP_WIDGET_RANGE:
                sign = -1 if direction == "near" else 1
                self._set(FOCUS_DRIVE, float(sign * NIKON_DRIVE_UNITS[steps]), self._refused)
            else:
                choices = [widget.get_choice(i) for i in range(widget.count_choices())]
                move = f"{direction.capitalize()} {steps}"
                if move not in choices:
                    raise CameraError(f"the body's {FOCUS_DRIVE} offers {choices}, not {move!r}")
                self._set(FOCUS_DRIVE, move, self._refused)
                if "None" in choices:  # the next move is only taken after a change of value
                    self._set(FOCUS_DRIVE, "None", self._refused)
        finally:
            if live:
                self._set(LIVE_VIEW, 0, "live view could not be turned off")

    _refused = "the body refused the focus move (is the lens's AF/MF switch on AF, and the focus not at its limit?)"

    def _set(self, name: str, value: object, refused: str) -> None:
        config = self._config()
        config.get_child_by_name(name).set_value(value)
        try:
            self._call(self._camera.set_config, config)
        except CameraError as error:
            raise CameraError(f"{refused}: {error}") from None

    def capture(self) -> Shot:
        gp = self._gp
        reported = self.reported()
        path = self._call(self._camera.capture, gp.GP_CAPTURE_IMAGE)
        camera_file = self._call(self._camera.file_get, path.folder, path.name, gp.GP_FILE_TYPE_NORMAL)
        data = bytes(memoryview(camera_file.get_data_and_size()))
        self._drain()
        return Shot(data=data, filename=path.name, reported=reported)

    def close(self) -> None:
        try:
            self._camera.exit()
        except self._gp.GPhoto2Error:
            pass
