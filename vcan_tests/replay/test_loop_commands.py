"""Which frames of a trace are the live loop's commands (``replay_port._loop_commands``) and its feedback
(``_assign_tpdos``), on made-up traces (the commands': SYNCs that reached the loop's time a varying delay after
their stamps, as under an emulator)."""
from __future__ import annotations

import can
import pytest

from fivebar_hil.cycle.replay_port import CLOCK_SLACK_S, LoopTimes, _clock_offset, _loop_commands

PERIOD = 0.05
RPDO = 0x200


def _trace(sync_delays: list[float], late: set[int], send_delay: float, clock: float = 0.0):
    """SYNC k stamped at k * PERIOD (+ ``clock``: the trace's clock ahead of the loop's), its time in the loop
    ``sync_delays[k]`` after; the loop's command for cycle k stamped 0.3 periods after the SYNC (1.2 periods for
    the cycles in ``late``: after the next SYNC, before the next cycle's), its send time ``send_delay`` after the
    stamp; the SYNC producer's repeat of the commands before after each SYNC whose command is late, 0.1 periods
    after it."""
    n = len(sync_delays)
    syncs = [clock + k * PERIOD for k in range(n)]
    frames, sync_t, sent = [], {}, {}
    for k in range(n):
        sync_t[k] = k * PERIOD + sync_delays[k]
        stamp = k * PERIOD + (1.2 if k in late else 0.3) * PERIOD
        sent[k] = stamp + send_delay
        frames.append((k, can.Message(arbitration_id=RPDO, data=bytes([k]), timestamp=clock + stamp)))
        if k - 1 in late:
            frames.append((k, can.Message(arbitration_id=RPDO, data=b"\xff", timestamp=clock + k * PERIOD
                                          + 0.1 * PERIOD)))
    frames.sort(key=lambda f: f[1].timestamp)
    return frames, syncs, LoopTimes(sync_t, sent)


@pytest.mark.parametrize("clock", [0.0, 3.7])
def test_a_late_command_is_its_cycles_when_the_syncs_reached_the_loop_late(clock) -> None:
    # SYNC delays of 0.2-3 ms (median 1.5 ms) and a command's send time 0.3 ms after its frame: the median
    # offset put the send time 1.2 ms before the frame, and the late cycles fell back to the SYNC's window
    delays = [2e-4, 1.5e-3, 3e-3, 1.5e-3, 1e-3, 2e-3, 1.5e-3, 2.5e-3, 1.5e-3, 1.5e-3]
    late = {3, 6}
    frames, syncs, loop = _trace(delays, late, 3e-4, clock)
    own = _loop_commands(frames, syncs, loop, {RPDO})
    taken = {k: frames[i][1].data[0] for i, k in own.items()}
    assert taken == {k: k for k in range(len(delays))}          # each cycle its own command, none a repeat
    assert all(frames[i][1].data != b"\xff" for i in own)


def test_the_offset_is_the_largest_difference_near_the_median() -> None:
    syncs = [k * PERIOD for k in range(8)]
    diffs = [-1e-3, -2e-3, -1.5e-4, -1e-3, -1e-3, -1e-3 + PERIOD, -3e-3, -1e-3]   # one SYNC numbered one off
    assert _clock_offset(diffs, syncs) == pytest.approx(-1.5e-4)
    assert _clock_offset(diffs[:1], syncs[:1]) == pytest.approx(-1e-3)


def test_a_frame_sent_after_the_send_time_is_not_taken() -> None:
    """The bound never passes the send time by more than the slack: a repeat sent after it stays the next
    cycle's."""
    delays = [2e-4] * 6
    frames, syncs, loop = _trace(delays, {2}, 3e-4)
    # the loop's send time of cycle 2 moved before its frame's stamp (beyond the slack): not taken for cycle 2
    sent = dict(loop.sent)
    sent[2] -= 3e-4 + 2e-4 + 2 * CLOCK_SLACK_S
    own = _loop_commands(frames, syncs, LoopTimes(loop.sync, sent), {RPDO})
    taken = {k: frames[i][1].data[0] for i, k in own.items()}
    assert taken.get(2) != 2 and taken[3] == 3, taken


def test_a_late_answer_is_replaced_by_this_syncs_until_the_set_is_complete() -> None:
    """The TPDOs of a cycle as the drivers' cyclic I/O keeps them (``CyclicIO`` stores the newest frame on a
    COB-ID until every COB-ID has one): the gauge's late answer to the SYNC before, then this SYNC's, then the
    drive's; a copy after the set was complete is late."""
    from fivebar_hil.cycle.replay_port import LoggedCycle, _assign_tpdos

    gauge, drive = 0x184, 0x181

    def frame(cid: int, value: int, t: float) -> tuple[int, can.Message]:
        return 0, can.Message(arbitration_id=cid, data=bytes([value, 0]), timestamp=t)

    frames = [frame(gauge, 1, 0.001), frame(gauge, 2, 0.002), frame(drive, 3, 0.003), frame(gauge, 4, 0.004)]
    cycles = [LoggedCycle(0.0)]
    _assign_tpdos(cycles, frames, {gauge, drive}, {gauge: 2, drive: 2}, strict_order=False)
    assert cycles[0].tpdo[gauge].data[0] == 2 and cycles[0].tpdo[drive].data[0] == 3
