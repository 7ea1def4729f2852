"""Row classes and tiles: a fit's programs compile per size class, not per image.

A problem's counted pixels (rows) are stored in a buffer of one of a few capacities
(`row_class`: 1,024 rows times a power of 4), cut into `TILES` tiles of equal size. A
program of that class takes the number of tiles that hold rows as data (`Terms.tiles`) and
loops over those tiles only (`over_tiles`), so every problem of the class runs the same
compiled program and pays for at most one partly filled tile: a class holds from a quarter
of its capacity (5 of its 16 tiles) to all of it, so at most a fifth of the work of a pass
over rows is padding, for any problem of more than `SMALLEST / 4` rows. Smaller problems
run in the smallest class's tiles of 64 rows.

From 32x32 to 1024x1024 pixels, a study meets six classes (the bundled default scene covers
612 to 625,782 pixels across that range), so each of a fit's programs compiles six times at most.
"""

import jax
import jax.numpy as jnp

SMALLEST = 1024  # rows of the smallest class
GROWTH = 4  # each class holds this many times the rows of the one below
TILES = 16  # tiles per class: a class's problems fill from TILES / GROWTH + 1 of them to all


def row_class(n: int) -> int:
    """The capacity (rows) of the class of a problem of `n` rows: `SMALLEST` times a power of `GROWTH`."""
    capacity = SMALLEST
    while capacity < n:
        capacity *= GROWTH
    return capacity


def tile_rows(capacity: int) -> int:
    """The rows of one tile of a class."""
    return capacity // TILES


def tiles_for(n: int, capacity: int) -> int:
    """How many tiles of a class of `capacity` rows hold a problem's `n` rows."""
    tile = tile_rows(capacity)
    return max(-(-n // tile), 1)


def over_tiles(fn, count, tile: int, capacity: int):
    """`fn(start)` for `start = 0, tile, ..., (count - 1) tile` (`count` traced), in one loop.

    `fn` returns `(rows, sums, peaks)`: `rows` a pytree of `(..., tile)` arrays (rows on the
    last axis), stacked tile-major into `(TILES, ..., tile)` buffers (`untile` gives them
    row-major; zero past the last tile): each tile's write is then one contiguous block; `sums`
    a pytree added over the tiles; `peaks` a pytree of maxima over them (`-inf` for no tile).
    **Returns:** `(rows, sums, peaks)` of the whole problem.
    """
    shapes = jax.eval_shape(fn, jnp.zeros((), jnp.int32))
    tiles = capacity // tile

    def zeros(s, fill=0):
        return jnp.full(s.shape, fill, s.dtype)

    rows = jax.tree.map(lambda s: jnp.zeros((tiles,) + s.shape, s.dtype), shapes[0])
    sums = jax.tree.map(zeros, shapes[1])
    peaks = jax.tree.map(lambda s: zeros(s, -jnp.inf), shapes[2])

    def body(t, carry):
        rows, sums, peaks = carry
        r, s, p = fn(t * tile)
        rows = jax.tree.map(lambda buf, x: jax.lax.dynamic_update_index_in_dim(buf, x, t, 0), rows, r)
        sums = jax.tree.map(jnp.add, sums, s)
        peaks = jax.tree.map(jnp.maximum, peaks, p)
        return rows, sums, peaks

    return jax.lax.fori_loop(0, count, body, (rows, sums, peaks))


def untile(x):
    """A tile-major `(TILES, ..., tile)` array (`over_tiles`' rows) as `(..., TILES * tile)`, row-major."""
    return jnp.moveaxis(x, 0, -2).reshape(x.shape[1:-1] + (x.shape[0] * x.shape[-1],))


def rows_slice(x, start, tile: int, axis: int):
    """`x[..., start:start + tile, ...]` along `axis` (`None` stays `None`)."""
    if x is None:
        return None
    return jax.lax.dynamic_slice_in_dim(x, start, tile, axis=axis % x.ndim)
