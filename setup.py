"""Only the C kernel of the planner needs setup.py; everything else is in pyproject.toml."""
from setuptools import Extension, setup

setup(ext_modules=[Extension("vsgate.planner.native._vskernel", sources=["vsgate/planner/native/_vskernel.c", "vsgate/planner/native/_vsrows.c"], extra_compile_args=["-O3"],
                             optional=True),
                 Extension("vsgate.planner.native._jerkvs", sources=["vsgate/planner/native/_jerkvs.c"], extra_compile_args=["-O3"],
                           optional=True),
                 Extension("drivers.sim._twinstep", sources=["drivers/sim/_twinstep.c"], extra_compile_args=["-O3"],
                           optional=True)])
