"""The CAN drive side: bus factory, CiA 402 master driver, simulated drives, object dictionaries."""
