"""`python -m benchmarks WHAT`: the speed benchmark against peers, or the stability study."""

import argparse
import pathlib
import sys

from ._common import BENCH_OUTPUTS, REPO, check_outputs


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    parser.add_argument("what", nargs="?", default="all", choices=["render", "fit", "all", "stability", "soak", "sizes", "shadows", "lights", "albedo"],
                        help="render/fit/all: speed against peers (docs/benchmarks.md); stability: where methods "
                        "fail (docs/stability.md); soak: many varied fits in one process (docs/soak.md); sizes: one "
                        "study over image sizes 32²-1024² (docs/sizes.md); shadows: what cast shadows and falloff cost, beside "
                        "Mitsuba 3 (docs/shadows.md); lights: fits with free lights (docs/lights.md); albedo: albedo-map fits "
                        "(docs/albedo.md); these five have their own options "
                        "(`python -m benchmarks soak --help`). Default all")
    parser.add_argument("--quick", action="store_true", help="a reduced run of about a minute")
    parser.add_argument("--smoke", action="store_true", help=argparse.SUPPRESS)  # seconds: the test suite's run
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("bench-results"),
                        help="output folder (default bench-results/)")
    parser.add_argument("--docs", action="store_true", help="write into the repository's docs/")
    parser.add_argument("--force", action="store_true", help="replace results already in the output folder")
    parser.add_argument("--charts", action="store_true",
                        help="stability only: redraw the charts from the output folder's stability.csv, fitting nothing")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["soak"]:  # its own options (`benchmarks.soak`)
        from . import soak

        return soak.main(argv[1:])
    if argv[:1] == ["shadows"]:  # its own options (`benchmarks.shadows`)
        from . import shadows

        return shadows.main(argv[1:])
    if argv[:1] == ["lights"]:  # its own options (`benchmarks.lights`)
        from . import lights

        return lights.main(argv[1:])
    if argv[:1] == ["albedo"]:  # its own options (`benchmarks.albedo`)
        from . import albedo

        return albedo.main(argv[1:])
    if argv[:1] == ["sizes"]:  # its own options (`benchmarks.size_study`)
        from . import size_study

        return size_study.main(argv[1:])
    args = _parser().parse_args(argv)
    out = REPO / "docs" if args.docs else args.out
    if args.what == "stability":
        from . import stability

        if args.charts and not (out / "stability.csv").is_file():
            raise SystemExit(f"benchmarks: error: --charts reads {out / 'stability.csv'}, which does not exist")
        check_outputs(out, stability.CHARTS if args.charts else stability.OUTPUTS, args.force)
        args.out = out
        return stability.main(args)
    from . import _common, report

    check_outputs(out, BENCH_OUTPUTS + report.CHARTS, args.force)
    return _common.main(args, out)


if __name__ == "__main__":
    sys.exit(main())
