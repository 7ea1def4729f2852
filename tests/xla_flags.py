"""The XLA flags the tests compile with (imported by conftest.py and run_suite.py).

The tests check numbers, not speed, and compiling dominates their time: they compile with LLVM's
optimisations off and XLA's CPU loop emitters in one piece (the fitter's own choice,
`diffphong.compiler_options`), which roughly halves each file's time. None of them turns on fast-math:
renders and fits of the default scene agree with those under XLA's defaults to 1e-13 (relative: a
few ulps, from other instruction choices), far inside every tolerance in the tests.

`DIFFPHONG_TEST_XLA_DEFAULTS=1` runs the tests as users' programs compile. Flags already in
`XLA_FLAGS` come after these, so they win. An XLA that no longer knows one of these flags would
abort at start-up, so a child process tries them first (once: its answer is passed on to child
processes in `DIFFPHONG_TEST_XLA_FLAGS_OK`), and the tests compile with XLA's defaults if it fails.
"""

import os
import subprocess
import sys

FLAGS = ("--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
         " --xla_cpu_use_fusion_emitters=false --xla_cpu_parallel_codegen_split_count=1")
_PROBE = "import jax, jax.numpy as jnp; jax.jit(lambda x: x + 1)(jnp.zeros(2)).block_until_ready()"


def accepted() -> bool:
    """Whether this XLA takes `FLAGS` (and the tests should use them); asked of a child process once."""
    if os.environ.get("DIFFPHONG_TEST_XLA_DEFAULTS", "0") not in ("", "0"):
        return False
    if "DIFFPHONG_TEST_XLA_FLAGS_OK" not in os.environ:
        env = {**os.environ, "XLA_FLAGS": FLAGS}
        probe = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=False)
        os.environ["DIFFPHONG_TEST_XLA_FLAGS_OK"] = "1" if probe.returncode == 0 else "0"
        if probe.returncode != 0:
            tail = (probe.stderr.strip().splitlines() or ["(no output)"])[-1]
            print(f"tests/xla_flags.py: this XLA refuses the tests' flags ({tail}); compiling with its defaults",
                  file=sys.stderr)
    return os.environ["DIFFPHONG_TEST_XLA_FLAGS_OK"] == "1"


def apply() -> None:
    """Put `FLAGS` before any `XLA_FLAGS` of this process's environment, where XLA takes them."""
    if accepted():
        os.environ["XLA_FLAGS"] = f"{FLAGS} {os.environ.get('XLA_FLAGS', '')}".strip()
