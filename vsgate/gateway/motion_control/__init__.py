"""The gateway's motion control: motions on the servo loop, path stop, override and resume, the re-timing worker and its stop tables, reboots, the servo view."""
