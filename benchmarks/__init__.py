"""Benchmarks and studies of diffphong and its fitter: run from a checkout, never installed.

    python -m benchmarks render|fit|all [--quick] [--out DIR | --docs] [--force]
    python -m benchmarks stability [--quick] [--out DIR | --docs] [--force]

They import the library (`diffphong`, `fitting`), never the reverse, and write the figures
and tables of `docs/` (with `--docs`). Peers: OpenGL on Mesa's llvmpipe (`gl`), scipy's
`least_squares` and Adam (`fit`). Extra dependencies: `pip install -e '.[bench]'`.
"""
