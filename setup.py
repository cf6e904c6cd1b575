"""The build's one part that pyproject.toml cannot say: the compiled law
(ddhcd_rt/control/_lawcore.c), built by pip at install. Optional: where no C compiler
or no Python headers are, the build goes on without it and the controller runs the
pure-Python law (it says which in its log and summary)."""

from setuptools import Extension, setup

setup(ext_modules=[Extension(
    "ddhcd_rt.control._lawcore", ["ddhcd_rt/control/_lawcore.c"], optional=True,
    # the law's arithmetic as written: no fused multiply-adds (law.py is the reference)
    extra_compile_args=["-O3", "-ffp-contract=off"])])
