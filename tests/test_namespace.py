"""The emulator in its own process, the two ends on udp_multicast in a private network
namespace (sdc_hil/bus/netns.py, multicast.py, site.py).

The closed-loop test needs root and iproute2; it skips elsewhere and says why, except under
CI, which runs as root and installs iproute2 (tools/test): there it must run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import can
import pytest
from can.interfaces.udp_multicast import UdpMulticastBus

from sdc_hil.bus.multicast import LoopbackMulticastBus, interfaces
from sdc_hil.bus.netns import why_not_private_network
from sdc_hil.bus.site import Where, place_emulator

CHILD = Path(__file__).with_name("namespace_child.py")
CYCLES = 300  # lockstep: 0.3 s of plant time, the rise of table2_group1's reference
REL_TRACKING = 0.02  # as over vcan0 (tests/socketcan): the frames' quantization
REL_PEAK_SPEED = 0.10


def test_the_multicast_bus_refuses_a_namespace_with_a_way_out() -> None:
    if interfaces() == ["lo"]:
        pytest.skip("this process's namespace has only lo")
    with pytest.raises(can.CanInitializationError, match="private network namespace"):
        LoopbackMulticastBus()


def test_the_multicast_bus_skips_its_own_echoes_within_one_receive(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """None from recv(0) means nothing is waiting, not "our own frame came first": the
    emulator drains a backlog until None. The socket is replaced by a list of datagrams."""
    waiting = [can.Message(arbitration_id=i) for i in (0x181, 0x281, 0x080, 0x181)]
    timeouts: list[float | None] = []

    def datagram(self: UdpMulticastBus, timeout: float | None) -> tuple[can.Message | None,
                                                                         bool]:
        timeouts.append(timeout)
        return (waiting.pop(0) if waiting else None), False

    monkeypatch.setattr(UdpMulticastBus, "_recv_internal", datagram)
    bus = object.__new__(LoopbackMulticastBus)  # no socket: only the echo logic runs
    bus._sent = {0x181, 0x281}  # the frames this end sends
    assert bus._recv_internal(0.5)[0].arbitration_id == 0x080
    assert timeouts == [0.5, 0.0, 0.0], "only the first wait may block"
    assert bus._recv_internal(0.0) == (None, False)  # an echo, then nothing


def test_asked_for_in_process_says_so_and_warns() -> None:
    p = place_emulator(in_process_only=True)
    assert p.where is Where.IN_PROCESS
    assert "WARNING" in p.line and "not meaningful" in p.line


@pytest.mark.timeout(600)
def test_namespace_closed_loop_carries_the_frames_both_ways(tmp_path: Path) -> None:
    reason = why_not_private_network()
    if reason is not None:
        if os.environ.get("CI") == "true":  # CI runs as root with iproute2 (tools/test)
            pytest.fail(f"no private network namespace under CI: {reason}")
        pytest.skip(f"no private network namespace here: {reason}")
    done = subprocess.run([sys.executable, str(CHILD), str(CYCLES)], capture_output=True,
                          text=True, timeout=540, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    r = json.loads(done.stdout)
    assert r["interfaces"] == ["lo"], "traffic could leave the namespace"
    assert r["fault"] is None and r["cycles"] == CYCLES
    # every SYNC answered (controller -> drive -> controller), every torque applied
    # (controller -> drive), no echo of a frame's own sender taken for the other end's
    assert r["feedback_misses"] == 0 and r["rejects"] == {}
    assert r["rig_rows"] == CYCLES, "one trace row per SYNC the emulator received"
    assert r["torque_error"] <= 1e-3, "the drive applied the controller's torques"
    assert "no rejects" in done.stderr and f"syncs {CYCLES} (superseded 0)," in done.stderr
    bus, ref = r["bus"], r["ref"]
    for key in ("rmse", "mae", "iae"):
        assert bus[key] == pytest.approx(ref[key], rel=REL_TRACKING), key
    assert bus["mvf"] == pytest.approx(ref["mvf"], rel=REL_PEAK_SPEED)
    assert bus["max_violation"] <= 1e-3


@pytest.mark.timeout(600)
def test_run_emulate_defaults_to_a_synchronous_drive_on_the_wall_clock(tmp_path: Path) -> None:
    """`run --emulate` takes the same site as the demo (its own process in a namespace here
    as root, else in process with the warning), a synchronous drive and the realtime plant;
    the final DISABLE reaches the emulator, which reports its state and writes its trace."""
    trace = tmp_path / "rig.npz"
    # A stall of the host must not end the run: 10^6 cycles and a 1 s drive watchdog. And
    # SCHED_FIFO where permitted (as deployed): beside two CPU-bound jobs on a 2-core VM the
    # loop missed 49-90 % of its deadlines without it, and the wall-clock plant once drifted
    # past the trip.
    done = subprocess.run(
        [sys.executable, "-m", "sdc_hil.cli", "run", "--scenario", "table2_group1",
         "--start", "scenario", "--seconds", "0.3", "--watchdog-cycles", "1000000",
         "--sched-fifo", "50",
         "--emulate", "--emulate-trace", str(trace), "--emulate-watchdog-ms", "1000",
         "--json", str(tmp_path / "run.json")],
        capture_output=True, text=True, timeout=540, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    first = next(line for line in done.stderr.splitlines() if "drive emulator:" in line)
    own = why_not_private_network() is None
    assert ("private network namespace (only lo)" in first) == own, first
    assert ("WARNING" in first) == (not own), first
    assert "synchronous drive, plant clock realtime" in done.stderr
    r = json.loads((tmp_path / "run.json").read_text())
    assert r["emulated_drive"] == {"state": "disabled", "applied_torque": 0.0, "fault": "NONE"}
    assert r["cycles"] == 300 and r["fault"] is None
    assert trace.stat().st_size > 0
