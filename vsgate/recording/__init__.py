"""Recording of executions (CAN log + sidecar) and reading them back as setpoints.

``format``: file names, the sidecar's format tag, what writer and reader share; ``writer``: the
recorder and the recordings directory with retention; ``decode``: frames to servo cycles;
``reader``: recordings and plan files to setpoints.
"""
