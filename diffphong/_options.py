"""`RenderOptions`: how fragments are shaded, as one checked, static value."""

import dataclasses
import functools

import equinox as eqx

from ._constants import INTERPOLATIONS as INTERPOLATIONS, SHADINGS as SHADINGS, SPECULARS as SPECULARS
from ._errors import OptionError, check_option


class RenderOptions(eqx.Module):
    """The shading options of `render` and `shade` (and of the fitter's terms).

    All fields are static: a `RenderOptions` is a pytree without leaves, so two renders
    with equal options share one compilation.

    **Attributes:**

    - `shading`: `"flat"` (the model at each face centroid with the face normal),
      `"gouraud"` (the model at the vertices with vertex normals, the intensity
      interpolated) or `"phong"` (position and normal interpolated, the normal
      renormalised, the model per pixel).
    - `specular`: `"phong"` (`max(R.E, 0)`) or `"blinn"` (`max(N.H, 0)`, OpenGL).
    - `interpolation`: `"perspective"` (perspective-correct, as OpenGL) or `"screen"`
      (linear in pixel coordinates: the seed's scanline rule).
    - `two_sided`: flip the normal of faces seen from behind (OpenGL's
      `GL_LIGHT_MODEL_TWO_SIDE`); one-sided by default, as OpenGL.
    - `shadows`: cast shadows: each light's contribution at a shaded point is kept only where
      the segment to the light meets no triangle of the mesh (`diffphong._visibility`: the rule,
      the shadow-ray origins of each shading mode, the self-intersection offset). Off by
      default (the seed's model: lights shine through the mesh).

    Invalid values raise `OptionError` listing the valid ones.
    """

    shading: str = eqx.field(default="phong", static=True)
    specular: str = eqx.field(default="phong", static=True)
    interpolation: str = eqx.field(default="perspective", static=True)
    two_sided: bool = eqx.field(default=False, static=True)
    shadows: bool = eqx.field(default=False, static=True)

    def __check_init__(self):
        check_option("shading", self.shading, SHADINGS)
        check_option("specular", self.specular, SPECULARS)
        check_option("interpolation", self.interpolation, INTERPOLATIONS)
        check_option("two_sided", self.two_sided, (False, True))
        check_option("shadows", self.shadows, (False, True))

    def as_dict(self) -> dict:
        """The options as keyword arguments (`render(scene, material, **options.as_dict())`)."""
        return as_dict(self)

    def replace(self, **changes) -> "RenderOptions":
        """A copy with some options changed (`None` values are ignored), validated again."""
        return replaced(self, **changes)


FIELDS = ("shading", "specular", "interpolation", "two_sided", "shadows")


# The bodies of `RenderOptions.as_dict` and `.replace`, as functions for this module's own use:
# equinox binds a Module's method anew on every access from an instance (~0.05 ms each here).
def as_dict(options: RenderOptions) -> dict:
    return {name: getattr(options, name) for name in FIELDS}


def replaced(options: RenderOptions, **changes) -> RenderOptions:
    return options_of(**{**as_dict(options), **{k: v for k, v in changes.items() if v is not None}})


@functools.lru_cache(maxsize=64)
def _cached(*values) -> RenderOptions:
    return RenderOptions(*values)


def options_of(**fields) -> RenderOptions:
    """`RenderOptions(**fields)`, one shared instance per distinct value: building and checking an
    equinox Module costs ~0.1 ms, which a fit would pay several times a call (it is immutable)."""
    values = tuple(fields.get(f.name, f.default) for f in dataclasses.fields(RenderOptions))
    try:
        hash(values)
    except TypeError:  # an unhashable value: the constructor's own check names it
        return RenderOptions(**fields)
    if set(fields) - set(FIELDS):  # an unknown keyword: the constructor's own error
        return RenderOptions(**fields)
    return _cached(*values)


def resolve_options(options: RenderOptions | str | None = None, **keywords) -> RenderOptions:
    """One `RenderOptions` from an optional `options` value and keyword options (`None`: not given).

    A string `options` is the shading (so `shade(fragments, scene, material, "flat")` keeps
    working). A keyword that disagrees with a given `options` raises `OptionError` naming
    it, so that neither silently wins.
    """
    given = {k: v for k, v in keywords.items() if v is not None}
    if isinstance(options, str):
        given = {"shading": options, **given}
        if given["shading"] != options:
            raise OptionError(f"shading={given['shading']!r} conflicts with the positional shading {options!r}")
        options = None
    if options is None:
        return options_of(**given)
    if not isinstance(options, RenderOptions):
        raise OptionError(f"options must be a diffphong.RenderOptions, got {type(options).__name__}")
    for name, value in given.items():
        if getattr(options, name) != value:
            raise OptionError(
                f"{name}={value!r} conflicts with options.{name}={getattr(options, name)!r}; give one or the other"
            )
    return options
