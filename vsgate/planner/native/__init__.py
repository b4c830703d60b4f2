"""The C kernels of the planner (built by setup.py; bound with ctypes by the modules that twin them: vs.kernel, constraint.rnea, constraint.rows_kernel, geometry.paths)."""
