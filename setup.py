"""Builds the optional C++ z-buffer (`diffphong._zbuffer`); the metadata lives in pyproject.toml.

Without a working C++17 compiler (or without jaxlib's FFI headers) the build prints a warning
and the install goes on: `rasterize` then runs its pure-JAX path.
"""

import os
import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


def _ffi_include_dir() -> str:
    try:
        import jax.ffi

        return jax.ffi.include_dir()
    except Exception:  # jax itself may fail to import where only jaxlib is present
        import jaxlib

        return os.path.join(os.path.dirname(os.path.abspath(jaxlib.__file__)), "include")


class OptionalBuildExt(build_ext):
    """`build_ext` that turns a failed compilation into a warning."""

    def run(self):
        try:
            super().run()
        except Exception as e:  # no compiler at all: distutils raises before compiling
            self._warn(e)

    def build_extension(self, ext):
        try:
            ext.include_dirs.append(_ffi_include_dir())
            if self.compiler.compiler_type == "msvc":
                ext.extra_compile_args = ["/O2", "/std:c++17", "/fp:precise", "/EHsc"]
            else:
                # No FMA contraction: the kernel must round exactly as the JAX path does.
                ext.extra_compile_args = ["-O3", "-std=c++17", "-ffp-contract=off", "-fno-wrapv", "-fvisibility=hidden", "-pthread"]
                ext.extra_link_args = ["-pthread"]
            super().build_extension(ext)
        except Exception as e:
            self._warn(e)

    @staticmethod
    def _warn(error):
        print(
            "WARNING: diffphong's C++ z-buffer (diffphong/_zbuffer.cc) was not built "
            f"({type(error).__name__}: {error}). rasterize will use its slower pure-JAX path; "
            "install a C++17 compiler and reinstall diffphong to build it.",
            file=sys.stderr,
        )


setup(
    ext_modules=[Extension("diffphong._zbuffer", ["diffphong/_zbuffer.cc", "diffphong/_visibility.cc"],
                           depends=["diffphong/_threads.h"], language="c++")],
    cmdclass={"build_ext": OptionalBuildExt},
)
