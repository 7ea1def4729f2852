"""The renderer's lighting, split at the material: the public surface the fitter builds on.

`shade` evaluates these same functions; code that precomputes the material-independent terms
once (e.g. `fitting`) uses them instead of reaching into private modules, so the Phong formula
has one definition in the project.

- `face_geometry`, `vertex_geometry`, `point_geometry`: the material-independent terms
  `(n_dot_l, base, weight)` of flat, Gouraud and Phong shading (Phong's in two parts: `point_frame`,
  what does not depend on the lights, and `point_terms`, which lights it); `pixel_samples` the pixels' corner
  gathers; `front_facing` which faces face the camera.
- `falloff`: each light's distance falloff `1 / (kc + kl d + kq d^2)` at points, the weight
  `w_i` that `light_coefficients` folds into the intensities.
- `light_sum`, `diffuse_sum`, `specular_sum`, `specular_sum_and_derivative`, `light_terms`, `combine`: the
  terms combined with the light intensities and the material; `radiance` the whole model; `safe_pow`.
- `visibility`, `lifted`: cast shadows (whether a light reaches a point, the shadow-ray origin of a
  point lifted off its flat face; the rule is in `diffphong._visibility`); `face_visibility`,
  `vertex_visibility`, `point_visibility`: each mode's visibility on its own, computed once and handed
  to `face_geometry`, `vertex_geometry`, `point_geometry` as `visible=` (e.g. once per scene for many fits).
- `albedo_weights`: an albedo map's values and weights at points (`rd(x) = sum_j w_j a_{k_j}`), as the
  shading reads it.
- `canvas_face_ids`, `pixel_fragments`: visibility and fragments for an image size given as data
  (a flat canvas), so that one compiled program serves a class of image sizes.
"""

from ._lighting import (
    combine as combine,
    diffuse_sum as diffuse_sum,
    falloff as falloff,
    geometry as geometry,
    light_coefficients as light_coefficients,
    light_sum as light_sum,
    light_terms as light_terms,
    radiance as radiance,
    safe_pow as safe_pow,
    specular_sum as specular_sum,
    specular_sum_and_derivative as specular_sum_and_derivative,
)
from ._albedo import weights as albedo_weights
from ._raster import canvas_face_ids as canvas_face_ids, pixel_fragments as pixel_fragments
from ._visibility import lifted as lifted, visibility as visibility
from ._shading import (
    face_geometry as face_geometry,
    face_visibility as face_visibility,
    front_facing as front_facing,
    pixel_samples as pixel_samples,
    point_frame as point_frame,
    point_geometry as point_geometry,
    point_terms as point_terms,
    point_visibility as point_visibility,
    vertex_geometry as vertex_geometry,
    vertex_visibility as vertex_visibility,
)
