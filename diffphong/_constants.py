"""Constants shared across the package: limits and the vocabularies of the render options."""

# The largest image in pixels: pixel indices are int32, and a header that claims more is refused
# before any memory is allocated.
MAX_PIXELS = 2**28

SHADINGS = ("flat", "gouraud", "phong")
SPECULARS = ("phong", "blinn")
INTERPOLATIONS = ("perspective", "screen")
PROJECTIONS = ("perspective", "orthographic")
