"""Master-side following supervision and the in-position test, on matching cycles.

Every cycle the servo loop records the targets it latched with each SYNC (:meth:`FollowingWatch.latched`)
and, at the start of the next cycle, hands the watch the TPDO1 answers received so far
(:meth:`FollowingWatch.check`). Each drive answers every SYNC with one TPDO1, so the n-th answer of a drive
belongs to SYNC n + offset; the watch keeps, per drive, the smallest ``syncs sent − answers received`` seen
(an answer can never come before its SYNC), re-taken over a window of ``OFFSET_WINDOW`` cycles so a lost
frame shifts it only that long. While answers are missing (a lost frame, a SYNC the drive skipped, or an
answer still on its way: counting cannot tell them apart) the answer may belong to any SYNC from the offset's
to the last one sent, and the watch takes the candidate whose target is nearest the position. The position actual of the answer to SYNC k is compared with the target
latched at SYNC k − ``streaming.feedback_delay_cycles``. A late answer is therefore "no answer yet" (the
feedback timeout of :mod:`vsgate.streaming.feedback` supervises that), never a following error.

Faults (:class:`drivers.cia402_monitor.DriveFault`), whatever the drive supervises itself:

* ``following_error``: |position actual − matched target| above the joint's window (rad; the profile's
  ``streaming.following_error_window``, what the master writes to 0x6065);
* ``frozen_feedback``: a drive that keeps answering with the same position actual for at least
  ``FROZEN_ANSWERS`` answers while its matched target moved by more than half its window;
* ``feedback_lost`` before the feedback timeout: drives that stop answering while their targets move on beyond
  the window from the last position actual they answered (counted from ``FROZEN_ANSWERS`` + the feedback
  delay SYNCs of silence on; every such drive named). Late answers within that are matched as above; beyond
  it the master no longer knows the arm is within its window of the commanded path (a real drive that misses
  its setpoints holds the last one, then sees a jump). The feedback timeout (:mod:`vsgate.streaming.feedback`)
  stays for drives that stop answering while the arm holds or moves slowly.

In position: a joint whose answers were within ``streaming.position_window`` (rad) of its held target,
matched, for the last n answers (:meth:`FollowingWatch.in_position`). Errors are in rad at the joint.
"""
from __future__ import annotations

from collections import deque

from drivers.cia402_monitor import DriveFault, Tpdo1Feedback
from vsgate.profile import Profile

#: answers with an unchanged position actual (and the target moving) that make a frozen drive
FROZEN_ANSWERS = 3
#: cycles over which the answer offset of a drive is re-taken (a lost TPDO1 shifts it at most this long)
OFFSET_WINDOW = 64


class FollowingWatch:
    """Following error, frozen feedback and in-position of every drive, in joint order (see module doc)."""

    def __init__(self, profile: Profile, feedback: list[Tpdo1Feedback], history: int):
        st = profile.streaming
        self.node_ids = tuple(d.node_id for d in profile.drives)
        self.names = profile.joint_names
        self.counts_per_rad = [abs(d.counts_per_rad) for d in profile.drives]
        self.windows = [float(st.following_error_window)] * len(self.node_ids)
        self.position_window = float(st.position_window)
        self.delay = int(st.feedback_delay_cycles)
        self.feedback = feedback
        self._targets: deque[tuple[int, list[int]]] = deque(maxlen=max(8, history + self.delay + 2))
        n = len(self.node_ids)
        self.peak = [0.0] * n
        #: |position actual − matched target| of the latest answer (rad), NaN before one
        self.error = [float("nan")] * n
        self.restart()

    def restart(self) -> None:
        """Forget targets and answers (after an enable: the drives' history before it does not count)."""
        n = len(self.node_ids)
        self._targets.clear()
        self._seen = [f.count for f in self.feedback]
        self._offset: list[int | None] = [None] * n
        self._above = [0] * n
        self._above_min = [0] * n
        self._frozen = [0] * n
        self._frozen_at: list[tuple[int, int] | None] = [None] * n  # (position, target) when it froze
        self._in_window = [0] * n
        self._last: list[tuple[int, int] | None] = [None] * n  # (position actual, SYNCs sent) of the last answer

    def reset_peak(self) -> None:
        self.peak = [0.0] * len(self.node_ids)

    def latched(self, sync: int, targets: list[int]) -> None:
        """SYNC number ``sync`` (1-based, the loop's) latched ``targets`` (counts, joint order)."""
        self._targets.append((sync, list(targets)))

    def _target_at(self, sync: int) -> list[int] | None:
        if not self._targets:
            return None
        first = self._targets[0][0]
        i = sync - first
        if 0 <= i < len(self._targets) and self._targets[i][0] == sync:
            return self._targets[i][1]
        for s, t in self._targets:  # a gap in the numbering (never while enabled): search
            if s == sync:
                return t
        return None

    def _answered_sync(self, j: int, syncs: int, count: int) -> tuple[int, int]:
        """The SYNCs the latest answer of joint j may belong to, (earliest, latest) (see module doc): by the
        offset, or later by up to the answers missing since (a lost frame or a SYNC the drive skipped, which
        counting alone cannot tell from a late answer; the latest is never after the last SYNC sent)."""
        x = syncs - count
        off = self._offset[j]
        if off is None or x <= off:
            self._offset[j], self._above[j] = x, 0
            return count + x, count + x
        self._above_min[j] = x if self._above[j] == 0 else min(self._above_min[j], x)
        self._above[j] += 1
        if self._above[j] >= OFFSET_WINDOW:  # answers one SYNC behind for that long: a lost frame
            self._offset[j], self._above[j] = self._above_min[j], 0
        return count + self._offset[j], count + x

    def _matched(self, j: int, position: int, earliest: int, latest: int) -> tuple[int, int] | None:
        """(target sync, target) of the candidate SYNCs [earliest, latest] whose target is nearest ``position``
        (None: no candidate's target is known). With one candidate (the usual case) that is the match; with
        several, the benefit of the doubt: a drive that does not follow is far from all of them."""
        best = None
        for answered in range(latest, earliest - 1, -1):
            targets = self._target_at(answered - self.delay)
            if targets is None:
                continue
            err = abs(position - targets[j])
            if best is None or err < best[0]:
                best = (err, answered, targets[j])
            if err == 0:
                break
        return None if best is None else (best[1], best[2])

    def check(self, now: float, syncs: int, held: list[int], first_sync: int) -> DriveFault | None:
        """The answers since the last call against the targets they answer. ``syncs``: SYNCs sent so far;
        ``held``: the targets the drives hold now (for in-position); ``first_sync``: the running motion's
        first SYNC (0 while holding), for the cycle named in a fault."""
        cause = None
        silent: list[tuple[int, int, float]] = []
        for j, f in enumerate(self.feedback):
            count = f.count
            position = f.position
            if count == self._seen[j]:
                gap = self._silence_gap(j, syncs)
                if gap is not None:
                    silent.append((j, syncs - self._last[j][1], gap))
                continue
            self._seen[j] = count
            self._last[j] = (position, syncs)
            match = self._matched(j, position, *self._answered_sync(j, syncs, count))
            if match is None:
                continue
            answered, target = match
            target_sync = answered - self.delay
            err = abs(position - target) / self.counts_per_rad[j]
            self.error[j] = err
            if err > self.peak[j]:
                self.peak[j] = err
            self._in_window[j] = self._in_window[j] + 1 if target == held[j] and err <= self.position_window else 0
            fault = self._frozen_check(j, position, target, now, answered, first_sync) \
                or self._window_check(j, err, now, answered, target_sync, first_sync)
            cause = cause or fault
        if cause is None and silent:
            cause = self._silence_fault(silent, now, syncs, first_sync)
        return cause

    def _window_check(self, j: int, err: float, now: float, answered: int, target_sync: int,
                      first_sync: int) -> DriveFault | None:
        if err <= self.windows[j]:
            return None
        return DriveFault("following_error", self.node_ids[j], None,
                          f"{self._who(j)}: following error {err:.4g} rad exceeds the window {self.windows[j]:g} rad "
                          f"({self._when(answered, first_sync)}: position actual answering SYNC {answered} against "
                          f"the target latched at SYNC {target_sync})", now)

    def _frozen_check(self, j: int, position: int, target: int, now: float, answered: int,
                      first_sync: int) -> DriveFault | None:
        at = self._frozen_at[j]
        if at is None or at[0] != position:
            self._frozen_at[j], self._frozen[j] = (position, target), 0
            return None
        self._frozen[j] += 1
        moved = abs(target - at[1]) / self.counts_per_rad[j]
        if self._frozen[j] < FROZEN_ANSWERS or moved <= 0.5 * self.windows[j]:
            return None
        return DriveFault("frozen_feedback", self.node_ids[j], None,
                          f"{self._who(j)}: position actual frozen for {self._frozen[j] + 1} answers while the target "
                          f"moved {moved:.4g} rad (more than half the window {self.windows[j]:g} rad; "
                          f"{self._when(answered, first_sync)})", now)

    def _silence_gap(self, j: int, syncs: int) -> float | None:
        """|latest target − last position actual answered| of a drive silent for more than FROZEN_ANSWERS +
        delay SYNCs (rad), when beyond its window; None otherwise."""
        last = self._last[j]
        if last is None or not self._targets or syncs - last[1] <= FROZEN_ANSWERS + self.delay:
            return None
        gap = abs(self._targets[-1][1][j] - last[0]) / self.counts_per_rad[j]
        return gap if gap > self.windows[j] else None

    def _silence_fault(self, silent: list[tuple[int, int, float]], now: float, syncs: int,
                       first_sync: int) -> DriveFault:
        """One fault naming every drive in ``silent`` ((joint, SYNCs without an answer, gap rad))."""
        joints = [j for j, _, _ in silent]
        counts = sorted({n for _, n, _ in silent})
        span = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
        gap = max(g for _, _, g in silent)
        who = self._who(joints[0]) if len(joints) == 1 else \
            "nodes " + ", ".join(str(self.node_ids[j]) for j in joints)
        window = max(self.windows[j] for j in joints)
        return DriveFault("feedback_lost", self.node_ids[joints[0]], None,
                          f"{who}: no TPDO1 for {span} SYNCs while the target moved {gap:.4g} rad from the last "
                          f"position actual answered (beyond the following window {window:g} rad; "
                          f"{self._when(syncs, first_sync)})", now)

    def in_position(self, answers: int) -> bool:
        """Every joint within the position window of its held target for the last ``answers`` answers."""
        return all(n >= answers for n in self._in_window)

    def final_errors(self, held: list[int], positions: list[int]) -> list[float]:
        """|latest position actual − held target| per joint (rad)."""
        return [abs(p - t) / c for p, t, c in zip(positions, held, self.counts_per_rad)]

    def _when(self, answered: int, first_sync: int) -> str:
        if first_sync and answered >= first_sync:
            return f"cycle {answered - first_sync + 1} of the motion"
        return "while holding"

    def _who(self, j: int) -> str:
        return f"node {self.node_ids[j]} ({self.names[j]})"
