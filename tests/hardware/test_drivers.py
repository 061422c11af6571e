"""The SCPI drivers, the storage SCP and the rig against the protocol server on loopback, with and without faults.

The server runs in this process (a thread per connection) so that the tests can read its counters; the same server
behind ``carm-sim serve`` in a separate process is tested in test_serve.py.
"""

import contextlib
import time
from pathlib import Path

import numpy as np
import pytest

from xray6d.calibration.xray import xray_from_dicom
from xray6d.hardware.errors import (
    DeviceRefused, ExposureUncertain, ImageNotReceived, LinkError, MotionInProgress, MotionTimeout, OutOfRange,
    ReadbackMismatch,
)
from xray6d.hardware.images import StorageSCP
from xray6d.hardware.rig import Rig
from xray6d.hardware.scpi import ScpiCamera, ScpiCarm, ScpiLink, ScpiTable
from xray6d.hardware.sim.cstore import CStoreSender
from xray6d.hardware.sim.device import SimRig
from xray6d.hardware.sim.faults import FaultInjector, FaultSpec
from xray6d.hardware.sim.lab import SimulatedLab
from xray6d.calibration.placement import resting_on_board
from xray6d.hardware.sim.server import ProtocolServer
from xray6d.hardware.state import RigState
from tests.conftest import FIXTURES

STATES = [RigState(rx=10, ry=-5, rz=3, sid=1000, fov=250, tx=1, ty=2, tz=690),
          RigState(rx=-30, ry=20, rz=-40, sid=1200, fov=400, tx=-20, ty=15, tz=730),
          RigState(rx=0, ry=44, rz=10, sid=960, fov=160, tx=30, ty=-35, tz=665)]


@contextlib.contextmanager
def served(lab, faults: FaultSpec | None = None, time_scale=0.002, timeout_s=0.5, via="tcp", **rig_kw):
    sim = SimRig(lab, seed=5, time_scale=time_scale)
    scp = StorageSCP(port=0)
    server = ProtocolServer(sim, FaultInjector(faults), CStoreSender(*scp.address))
    if via == "tcp":
        host, port = server.serve_tcp()
        url = f"socket://{host}:{port}"
    else:
        url = server.serve_pty()
    links = []

    def link(timeout=timeout_s):
        links.append(ScpiLink(url, timeout_s=timeout, backoff_s=0.005))
        return links[-1]

    rig_kw.setdefault("image_timeout_s", 5.0)
    # Rendering a camera frame takes up to a few hundred ms on a loaded CI machine: its link waits longer.
    rig = Rig(ScpiCarm(link(), lab.carm), ScpiTable(link(), lab.carm), scp, ScpiCamera(link(1.0)), settle_s=0,
              **rig_kw)
    try:
        yield server, sim, scp, rig
    finally:
        for ln in links:
            ln.close()
        server.shutdown()
        scp.close()


def _check_frame(capture, sim, commanded: RigState, lab):
    """The received DICOM's geometry is the commanded one (SID, FOV exactly; angles within the positioning error)."""
    ds = capture.dataset
    truth = next(e.truth for e in sim.exposures if e.uid == capture.uid)
    assert float(ds.DistanceSourceToDetector) == pytest.approx(commanded.sid, abs=1e-9)
    np.testing.assert_array_equal(xray_from_dicom(ds).K, truth["K_xray"])
    expected_K = lab.carm.xray_projection(commanded.sid, commanded.fov).K
    np.testing.assert_allclose(xray_from_dicom(ds).K, expected_K, rtol=1e-9)
    assert float(ds.PositionerSecondaryAngle) == pytest.approx(commanded.rx, abs=0.3)
    assert float(ds.PositionerPrimaryAngle) == pytest.approx(commanded.ry, abs=0.3)
    assert capture.optical.shape == (lab.camera.image_size[1], lab.camera.image_size[0])


def test_wire_path_move_expose_receive(lab, cube):
    with served(lab) as (server, sim, scp, rig):
        sim.place(cube, resting_on_board(cube, lab.board, "+z", 15.0))
        for st in STATES:
            reported = rig.move_to(st)
            assert abs(reported.rx - st.rx) < 0.3 and abs(reported.tx - st.tx) < 1.0
            cap = rig.capture()
            _check_frame(cap, sim, st, lab)
        assert scp.received == len(STATES) == len(sim.exposures)
        assert rig.identities()["carm"].startswith("XRAY6D,CARM-SIM")


def test_serial_path_over_a_pseudo_terminal(lab):
    with served(lab, via="pty") as (server, sim, scp, rig):
        rig.move_to(STATES[0])
        _check_frame(rig.capture(), sim, STATES[0], lab)


def test_out_of_range_is_refused_before_anything_is_sent(lab):
    with served(lab) as (server, sim, scp, rig):
        before = server.lines_received
        with pytest.raises(OutOfRange, match="sid=1500"):
            rig.move_to(RigState(sid=1500))
        with pytest.raises(OutOfRange, match="tz=900"):
            rig.table.move(tx=0, ty=0, tz=900)
        assert server.lines_received == before


def test_no_motion_command_while_axes_move(lab):
    with served(lab, time_scale=0.2) as (server, sim, scp, rig):
        rig.carm.move(rx=40, ry=0, rz=0, sid=1000, fov=300)
        moves = server.headers_received["CARM:MOVE"]
        with pytest.raises(MotionInProgress):
            rig.carm.move(rx=0, ry=0, rz=0, sid=1000, fov=300)
        assert server.headers_received["CARM:MOVE"] == moves
        rig.stop()
        assert not rig.carm.is_moving()


def test_device_refusal_is_typed_and_the_error_queue_drained(lab):
    with served(lab) as (server, sim, scp, rig):
        link = rig.carm.link
        with pytest.raises(DeviceRefused) as e:
            link.call("CARM:FROB", 1)
        assert e.value.code == -100
        assert (-100, "Command error; unknown CARM:FROB") in link.errors_seen
        assert link.query_text("SYST:ERR?") == '0.0,No error'


def test_readback_outside_tolerance_is_reported(lab):
    sloppy = SimulatedLab.from_file(FIXTURES / "lab" / "default.yaml",
                                    knobs=lab.knobs.model_copy(update={"carm": lab.knobs.carm.model_copy(
                                        update={"angle_error_deg": 5.0})}))
    with served(sloppy) as (server, sim, scp, rig):
        with pytest.raises(ReadbackMismatch, match="beyond tolerance"):
            for st in STATES:
                rig.move_to(st)


def test_ctrl_c_during_motion_stops_the_axes(lab):
    with served(lab, time_scale=0.5) as (server, sim, scp, rig):
        def interrupted(_):
            raise KeyboardInterrupt

        rig._sleep = interrupted
        with pytest.raises(KeyboardInterrupt):
            rig.move_to(RigState(rx=60, sid=1000, fov=300))
        assert not sim.moving("carm") and not sim.moving("table")
        assert server.headers_received["CARM:STOP"] == 1 and server.headers_received["TABL:STOP"] == 1


def test_motion_that_never_ends_times_out_and_stops(lab):
    with served(lab, time_scale=50.0, timeout_margin=1.0, timeout_floor_s=0.1) as (server, sim, scp, rig):
        t0 = time.monotonic()
        with pytest.raises(MotionTimeout):
            rig.move_to(RigState(rx=10, sid=1000, fov=300))
        assert time.monotonic() - t0 < 5
        assert not sim.moving("carm")


@pytest.mark.parametrize("kind", ["disconnect", "timeout", "stall", "garbled", "error"])
def test_each_link_fault_is_survived(lab, kind):
    spec = FaultSpec(seed=11, stall_s=0.8, rates={kind: 0.15})  # a stall outlasts the 0.5 s read timeout
    with served(lab, spec) as (server, sim, scp, rig):
        for st in STATES:
            rig.move_to(st)
            _check_frame(rig.capture(), sim, st, lab)
        assert server.faults.counts[kind] > 0
        # No exposure was fired twice for one capture, whatever was lost on the way.
        assert len(sim.exposures) == len(STATES) == scp.received


def test_lost_exposure_replies_do_not_expose_twice(lab):
    spec = FaultSpec(rates={"timeout": 1.0}, only=["XRAY:EXP?"])
    with served(lab, spec) as (server, sim, scp, rig):
        rig.move_to(STATES[0])
        cap = rig.capture()
        assert len(sim.exposures) == 1 and cap.uid == sim.exposures[0].uid
        assert server.faults.counts["timeout"] == 1


def test_an_exposure_slower_than_the_link_is_not_fired_twice(lab):
    # The driver gives up on XRAY:EXP? after the link's 0.5 s, reconnects and reads XRAY:LAST?. The exposure is still
    # under way on the old connection: the count must wait for it, or the driver sees no new exposure and fires again.
    with served(lab) as (server, sim, scp, rig):
        slow = sim._expose
        sim._expose = lambda: (time.sleep(1.2), slow())[1]
        rig.move_to(STATES[0])
        cap = rig.capture()
        # A second XRAY:EXP? would wait behind the first and fire after it: counted where the device receives it.
        assert server.headers_received["XRAY:EXP?"] == 1
        assert len(sim.exposures) == 1 and cap.uid == sim.exposures[0].uid


def test_an_exposure_that_cannot_be_accounted_for_is_not_repeated(lab):
    spec = FaultSpec(rates={"disconnect": 1.0}, only=["xray:exp?", "XRAY:LAST?"])
    with served(lab, spec) as (server, sim, scp, rig):
        rig.move_to(STATES[0])
        with pytest.raises(ExposureUncertain, match="not exposing again"):
            rig.capture()
        assert server.headers_received["XRAY:EXP?"] == 0  # every attempt was cut before it reached the device


def test_a_dead_link_is_reported_not_hung(lab):
    with served(lab) as (server, sim, scp, rig):
        server.faults.spec = FaultSpec(rates={"disconnect": 1.0})
        t0 = time.monotonic()
        with pytest.raises(LinkError, match="failed after 5 attempts"):
            rig.position()
        assert time.monotonic() - t0 < 5


def test_lost_and_duplicated_cstores(lab):
    spec = FaultSpec(seed=2, rates={"cstore_lost": 0.4, "cstore_duplicate": 0.4})
    with served(lab, spec, image_timeout_s=1.0) as (server, sim, scp, rig):
        lost = got = 0
        for st in STATES * 3:
            rig.move_to(st)
            try:
                _check_frame(rig.capture(), sim, st, lab)
                got += 1
            except ImageNotReceived:
                lost += 1
        assert lost == server.faults.counts["cstore_lost"] > 0
        assert got == scp.received and scp.duplicates == server.faults.counts["cstore_duplicate"] > 0
        assert scp.unclaimed() == []


# ------------------------------------------------------------------------ the server's limits and its per-device state

@contextlib.contextmanager
def _bare_server(lab, time_scale: float = 0.002, **kw):
    server = ProtocolServer(SimRig(lab, seed=1, time_scale=time_scale), **kw)
    host, port = server.serve_tcp()
    try:
        yield server, host, port
    finally:
        server.shutdown()


def _ask(sock, line: bytes) -> bytes:
    sock.sendall(line)
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = sock.recv(65536)
        if not chunk:
            break
        buf += chunk
    return buf


def test_each_device_has_its_own_error_queue_and_reset(lab):
    import socket

    # Motion at half real speed: the table's move below lasts long enough to be still under way when its MOV? comes
    # on a loaded machine (at 0.002 it took milliseconds, and the check flaked with two test workers on two cores).
    with _bare_server(lab, time_scale=0.5) as (server, host, port):
        carm, table = socket.create_connection((host, port)), socket.create_connection((host, port))
        assert _ask(table, b"TABL:MOVE 1,2\n").startswith(b"ERR -109")
        assert _ask(carm, b"CARM:FROB\n").startswith(b"ERR -100")
        # Codes are integers on the wire; each driver's drain reads its own device's error.
        assert _ask(carm, b"SYST:ERR?\n") == b'-100,"Command error; unknown CARM:FROB"\n'
        assert _ask(carm, b"SYST:ERR?\n") == b'0,"No error"\n'
        assert _ask(table, b"SYST:ERR?\n").startswith(b"-109,")
        # *RST on the C-arm's link stops the C-arm, not the table moving on its own link.
        assert _ask(table, b"TABL:MOVE 40,-30,720\n") == b"OK\n"
        assert _ask(carm, b"CARM:MOVE 20,10,0,1100,300\n") == b"OK\n"
        assert _ask(carm, b"*RST\n") == b"OK\n"
        assert _ask(carm, b"CARM:MOV?\n") == b"0\n" and _ask(table, b"TABL:MOV?\n") == b"1\n"
        carm.close()
        table.close()


def test_sim_place_opens_only_instrument_files_under_its_roots_and_echoes_no_content(lab, tmp_path):
    import socket

    secret = tmp_path / "secret.yaml"
    secret.write_text("token: s3cr3t-t0ken\n")
    allowed = tmp_path / "objects"
    allowed.mkdir()
    (allowed / "bad.yaml").write_text("name: x\ntoken: s3cr3t-t0ken\n")
    with _bare_server(lab, place_roots=[FIXTURES, allowed]) as (server, host, port):
        s = socket.create_connection((host, port))
        for path in (secret, allowed / "bad.yaml", Path("/etc/passwd"), allowed / ".." / "secret.yaml"):
            reply = _ask(s, f'SIM:PLACE "{path}",137.5,112.5,-15,180,0,0\n'.encode())
            assert reply.startswith(b"ERR -2"), reply
            assert b"s3cr3t" not in reply and b"root:" not in reply
        assert _ask(s, f'SIM:PLACE "{FIXTURES / "objects/cube.yaml"}",137.5,112.5,-15,180,0,0\n'.encode()) == b"OK\n"
        s.close()


def test_connection_cap_idle_timeout_and_backlog(lab):
    import socket

    with _bare_server(lab, max_connections=3, idle_timeout_s=0.5, reclaim_after_s=60) as (server, host, port):
        socks = [socket.create_connection((host, port)) for _ in range(3)]
        for s in socks:
            assert _ask(s, b"*IDN?\n").startswith(b'"XRAY6D')
        extra = socket.create_connection((host, port))
        assert b"too many connections" in _ask(extra, b"*IDN?\n")
        assert extra.recv(10) == b""  # and closed
        socks.pop().close()
        deadline = time.monotonic() + 5
        while server.connections >= 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        again = socket.create_connection((host, port))
        assert _ask(again, b"*IDN?\n").startswith(b'"XRAY6D')
        # A silent connection is closed after the idle timeout.
        again.settimeout(5)
        assert again.recv(10) == b""
        assert server.refused_connections == 1
        for s in socks + [again, extra]:
            s.close()
    with _bare_server(lab) as (server, host, port):
        # 30 clients connecting at once all get in (a backlog of 5 stalled every sixth by a SYN retry).
        many = [socket.create_connection((host, port), timeout=5) for _ in range(30)]
        assert all(_ask(s, b"*IDN?\n").startswith(b'"XRAY6D') for s in many)
        assert server._tcp.request_queue_size >= 64
        for s in many:
            s.close()


def test_a_full_server_reclaims_the_slot_of_the_socket_silent_longest_and_memory_stays_flat(lab):
    """32 idle sockets must not lock a driver out for the idle timeout: a new connection takes the slot of the one
    silent longest (beyond reclaim_after_s); one in use is never taken. Garbage does not grow the server."""
    import socket

    # 2 s: the first newcomer below comes ~0.2 s after the last command, with margin for a loaded machine
    with _bare_server(lab, max_connections=3, reclaim_after_s=2.0) as (server, host, port):
        socks = [socket.create_connection((host, port), timeout=5) for _ in range(3)]
        for s in socks:
            assert _ask(s, b"*IDN?\n").startswith(b'"XRAY6D')
            time.sleep(0.05)  # socks[0] is the one silent longest
        fresh = socket.create_connection((host, port), timeout=5)
        assert b"too many connections" in _ask(fresh, b"*IDN?\n")  # none silent long enough yet
        fresh.close()
        time.sleep(2.1)
        assert _ask(socks[1], b"*IDN?\n").startswith(b'"XRAY6D')  # in use again: not the one to go
        newcomer = socket.create_connection((host, port), timeout=5)
        assert _ask(newcomer, b"*IDN?\n").startswith(b'"XRAY6D')
        assert socks[0].recv(10) == b""  # its slot was reclaimed
        assert _ask(socks[1], b"*IDN?\n").startswith(b'"XRAY6D') and _ask(socks[2], b"*IDN?\n").startswith(
            b'"XRAY6D')
        assert server.connections == 3 and server.reclaimed_connections == 1 and server.refused_connections == 1

        def rss_mb() -> float:
            return int(Path("/proc/self/status").read_text().split("VmRSS:")[1].split()[0]) / 1024

        rng = np.random.default_rng(0)
        before = rss_mb()
        for i in range(600):
            line = bytes(rng.integers(33, 127, int(rng.integers(1, 80)), dtype=np.uint8)) + b"\n"
            _ask(newcomer, line)
        assert len(server.headers_received) < 40  # the known headers and one key for all the rest
        assert rss_mb() - before < 20, (before, rss_mb())
        for s in socks + [newcomer]:
            s.close()
