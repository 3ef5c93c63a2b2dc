"""The compiled kernels, built at install where a C compiler is (optional: without one the numpy paths run).
Everything else about the package is in pyproject.toml."""

from setuptools import Extension, setup

setup(ext_modules=[Extension("cdpr_printer.motion.shaper_kernel", ["cdpr_printer/motion/shaper_kernel.pyx"],
                             extra_compile_args=["-O3"], optional=True),
                   Extension("cdpr_printer.motion.rounding_kernel", ["cdpr_printer/motion/rounding_kernel.pyx"],
                             extra_compile_args=["-O3", "-ffp-contract=off"], optional=True),
                   Extension("cdpr_printer.model.modes_kernel", ["cdpr_printer/model/modes_kernel.pyx"],
                             extra_compile_args=["-O3"], optional=True)])
