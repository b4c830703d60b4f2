"""How tests/data/20261215T025120.400957Z-ur10-replay-loop.{log,json} were made: a short one-way motion
(0.2 s quintic from the ur10 home, 51 samples) replayed and recorded by vsgate as of commit ca3ad0f, the last
commit before the restructure (tools/replay.py, vsgate/recording.py), on simulated drives in lockstep:

    git worktree add /tmp/vsgate-old ca3ad0f
    cd /tmp/vsgate-old && PYTHONPATH=/tmp/vsgate-old /work/main/.venv/bin/python \
        /work/main/tests/data/make_pre_restructure_recording.py
    git worktree remove /tmp/vsgate-old

Not run by the tests (it needs that old tree); tests/test_replay.py (test_a_recording_written_before_the_restructure_still_replays)
reads and replays its output.
"""
import io
import os
import sys

import numpy as np

sys.path.insert(0, "/tmp/vsgate-old")  # vsgate as of ca3ad0f, before this checkout's vsgate
from vsgate.profile import load_profile
from vsgate.recording import write_plan_npz
from tools.replay import main, Lockstep

os.makedirs("/tmp/oldrec", exist_ok=True)
prof = load_profile("ur10")
p = prof.servo_period
n = int(round(0.2 / p)) + 1
s = np.linspace(0, 1, n); s = 10 * s**3 - 15 * s**4 + 6 * s**5
q = np.asarray(prof.home) + np.outer(s, [0.04, -0.03, 0.04, 0.05, -0.05, 0.06])
npz = write_plan_npz("/tmp/oldrec/short.npz", q, p, "ur10")
out, err = io.StringIO(), io.StringIO()
code = main([str(npz), "--profile", "ur10", "--can", "virtual:old-rec", "--sim-drives", "--record-dir", "/tmp/oldrec/rec"],
            timebase=Lockstep(), out=out, err=err)
print(code, out.getvalue(), err.getvalue())
