"""Recording of executions (CAN log + sidecar) and reading them back as setpoints."""
