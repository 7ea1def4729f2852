"""The project's exceptions: one base class, a subclass per kind of bad input."""


class DiffPhongError(ValueError):
    """Base class of every error diffphong raises for bad input."""


class MeshError(DiffPhongError):
    """A mesh is missing, unreadable or invalid (no faces, bad indices, NaN vertices)."""


class CameraError(DiffPhongError):
    """A camera is invalid (eye == target, up parallel to the view, bad fov or size)."""


class LightError(DiffPhongError):
    """Light positions and intensities are invalid or have mismatched shapes."""


class MaterialError(DiffPhongError):
    """Material coefficients are negative, NaN, or h < 1."""


class ImageError(DiffPhongError):
    """An image file is missing, unreadable, of an unsupported format or shape."""


class SceneFileError(DiffPhongError):
    """A TOML scene file is missing, malformed, or has missing/unknown/mistyped keys."""


class OptionError(DiffPhongError):
    """An option (shading, specular, interpolation, model, solver, loss ...) is not one of the valid ones."""


def check_option(name: str, value, valid) -> str:
    """Return `value` if it is one of `valid`, else raise `OptionError` listing the valid options."""
    if value not in valid:
        raise OptionError(f"unknown {name} {value!r}; valid: {', '.join(map(repr, valid))}")
    return value
