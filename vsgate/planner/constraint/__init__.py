"""Path constraints in the (s, ṡ) plane and the dynamics under the torque rows (Pinocchio, the RNEA kernel, the standard rows in one C call)."""
