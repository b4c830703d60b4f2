"""The gateway heartbeat (drivers.master.GatewayHeartbeat) on a bus whose receiver stalls: the send gives up
after its timeout and is counted as an error, instead of holding the calling thread (the servo loop's) for ever,
as canopen's Network.send_message, which sends without a timeout, did."""
from __future__ import annotations

import itertools
import threading

import can
import canopen

from drivers.master import GatewayHeartbeat

_channels = itertools.count()


def test_heartbeat_on_a_stalled_bus_gives_up_and_counts_the_error():
    channel = f"test-heartbeat-{next(_channels)}"
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    stalled = can.Bus(interface="virtual", channel=channel, rx_queue_size=1)  # never read: full after one frame
    now = [0.0]
    heartbeat = GatewayHeartbeat(network, period=0.1, clock=lambda: now[0], send_timeout=0.01)
    try:
        heartbeat.start()  # fills the stalled receiver's one-frame queue
        assert (heartbeat.sent, heartbeat.errors) == (1, 0)
        now[0] = 0.1
        ticked = threading.Thread(target=heartbeat.tick, daemon=True)
        ticked.start()
        ticked.join(10.0)  # "eventually": without a send timeout the tick never returns
        assert not ticked.is_alive()
        assert (heartbeat.sent, heartbeat.errors) == (1, 1)
        assert stalled.recv(0).arbitration_id == 0x77F  # the first heartbeat, from node 127
        now[0] = 0.2
        heartbeat.tick()  # the receiver has room again: the next heartbeat goes out
        assert (heartbeat.sent, heartbeat.errors) == (2, 1)
    finally:
        network.disconnect()
        stalled.shutdown()
