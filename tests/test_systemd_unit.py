"""The systemd units in deploy/ pass ``systemd-analyze verify``; the sd_notify protocol (READY=1, then
WATCHDOG=1 from the loop's heartbeat, which stop when the loop stops or hangs)."""

from __future__ import annotations

import itertools
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import require

from bridge.contract import load_contract
from bridge.notify import NullNotifier, SystemdNotifier, notifier_from_env
from controller.config import ControllerConfig
from controller.loop import ControlLoop

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
UNITS = ("mrhil-controller.service", "mrhil-can@.service")
REQUIRE_SYSTEMD_ENV = "MRHIL_REQUIRE_SYSTEMD"
CONTRACT = load_contract()


# ---- the unit files ------------------------------------------------------------------------------

def _unit(name: str) -> dict[str, list[str]]:
    """``{"Section.Key": [values...]}`` of a unit file (keys may repeat: ExecStart of a oneshot)."""
    out: dict[str, list[str]] = {}
    section = ""
    for raw in (DEPLOY / name).read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return out


def _verify_root(tmp_path: Path) -> Path:
    """A file-system root for ``systemd-analyze verify --root``: this host's system units, the
    deploy/ units installed in /etc/systemd/system, and the executables they name."""
    root = tmp_path / "root"
    for units in ("usr/lib/systemd/system", "lib/systemd/system"):
        if (Path("/") / units).is_dir() and not (Path("/") / units).is_symlink():
            shutil.copytree(Path("/") / units, root / units, symlinks=True)
    etc = root / "etc/systemd/system"
    etc.mkdir(parents=True)
    for name in UNITS:
        shutil.copy(DEPLOY / name, etc / name)
    for name in UNITS:
        for key in ("Service.ExecStart", "Service.ExecStop", "Service.ExecStartPre"):
            for cmd in _unit(name).get(key, []):
                exe = cmd.split()[0].lstrip("-@:+!")
                target = root / exe.lstrip("/")
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_text("#!/bin/sh\n")  # a stand-in: verify checks that it is executable
                target.chmod(0o755)
    return root


def test_units_pass_systemd_analyze_verify(tmp_path: Path) -> None:
    exe = shutil.which("systemd-analyze")
    require(REQUIRE_SYSTEMD_ENV, exe is not None, "systemd-analyze is not installed (Debian: systemd)")
    assert exe is not None
    root = _verify_root(tmp_path)
    proc = subprocess.run([exe, "verify", f"--root={root}", "mrhil-controller.service",
                           "mrhil-can@can0.service"], capture_output=True, text=True, timeout=60)
    # verify exits 0 on warnings such as an unknown key or a bad value: any output is a failure too
    assert proc.returncode == 0 and not proc.stdout.strip() and not proc.stderr.strip(), \
        f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"


def test_verify_catches_a_broken_unit(tmp_path: Path) -> None:
    exe = shutil.which("systemd-analyze")
    require(REQUIRE_SYSTEMD_ENV, exe is not None, "systemd-analyze is not installed (Debian: systemd)")
    assert exe is not None
    root = _verify_root(tmp_path)
    unit = root / "etc/systemd/system/mrhil-controller.service"
    unit.write_text(unit.read_text().replace("Type=notify", "Type=notifyy"))
    proc = subprocess.run([exe, "verify", f"--root={root}", "mrhil-controller.service"],
                          capture_output=True, text=True, timeout=60)
    assert "notifyy" in proc.stdout + proc.stderr


def test_controller_unit_settings() -> None:
    u = _unit("mrhil-controller.service")
    one = {k: v[-1] for k, v in u.items()}
    assert one["Service.Type"] == "notify"
    assert one["Service.Restart"] == "on-failure" and one["Service.RestartSec"]
    assert one["Service.WatchdogSec"]
    assert one["Service.CPUSchedulingPolicy"] == "fifo" and one["Service.CPUSchedulingPriority"] == "80"
    assert one["Service.LimitMEMLOCK"] == "infinity" and int(one["Service.LimitRTPRIO"]) >= 80
    assert set(one["Service.AmbientCapabilities"].split()) >= {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    start = one["Service.ExecStart"].split()
    assert start[1] == "control" and start[start.index("--config") + 1] == "/etc/mrhil/vehicle.toml"
    assert "mrhil-can@can0.service" in one["Unit.After"]


def test_can_unit_sets_bitrate_and_restart_ms() -> None:
    u = _unit("mrhil-can@.service")
    cmds = u["Service.ExecStart"]
    assert any("type can" in c and "restart-ms" in c and "bitrate" in c for c in cmds)
    env = u["Service.Environment"][-1]
    assert "CAN_BITRATE=500000" in env and "CAN_RESTART_MS=100" in env
    assert u["Service.Type"] == ["oneshot"]
    assert "sys-subsystem-net-devices-%i.device" in u["Install.WantedBy"][-1]


# ---- the protocol --------------------------------------------------------------------------------

class NotifySocket:
    """The supervisor's end: an AF_UNIX datagram socket bound in a temporary directory."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        self.sock.settimeout(0.05)
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            self.messages.append((time.monotonic(), data.decode()))

    def lines(self, key: str, since: float = -1.0) -> list[float]:
        """Arrival times of datagrams holding the line ``key`` (e.g. ``WATCHDOG=1``) after ``since``."""
        return [t for t, text in list(self.messages) if key in text.splitlines() and t > since]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[NotifySocket]:
    s = NotifySocket(tmp_path / "notify")
    yield s
    s.close()


def _wait(cond: object, timeout: float = 10.0) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():  # type: ignore[operator]
            return True
        time.sleep(0.02)
    return False


def test_notifier_sends_ready_and_rate_limited_watchdog(notify_socket: NotifySocket) -> None:
    t = [0.0]
    n = SystemdNotifier(str(notify_socket.path), watchdog_usec=1_000_000, clock=lambda: t[0])
    n.ready("live")
    for step in range(10):  # 10 calls 0.1 s apart: one ping per 0.25 s (a quarter interval)
        t[0] = 0.1 * step
        n.watchdog()
    n.stopping()
    assert _wait(lambda: len(notify_socket.messages) >= 2 + n.pings)
    texts = [m for _, m in notify_socket.messages]
    assert texts[0] == "READY=1\nSTATUS=live"
    assert n.pings == 4 and texts[1:-1] == ["WATCHDOG=1"] * 4  # at t = 0, 0.3, 0.6, 0.9 s
    assert texts[-1] == "STOPPING=1"
    n.close()


def test_no_watchdog_interval_no_pings_and_abstract_names(notify_socket: NotifySocket) -> None:
    n = SystemdNotifier(str(notify_socket.path))
    n.watchdog()
    assert n.pings == 0 and n.sent == 0
    name = f"@mrhil-test-{uuid.uuid4().hex[:8]}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind("\0" + name[1:])
        server.settimeout(2.0)
        SystemdNotifier(name).ready()
        assert server.recv(64) == b"READY=1"


def test_notifier_from_env() -> None:
    assert isinstance(notifier_from_env({}), NullNotifier)
    n = notifier_from_env({"NOTIFY_SOCKET": "/run/x", "WATCHDOG_USEC": "2000000"})
    assert isinstance(n, SystemdNotifier) and n.watchdog_usec == 2_000_000
    other = notifier_from_env({"NOTIFY_SOCKET": "/run/x", "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"})
    assert isinstance(other, SystemdNotifier) and other.watchdog_usec is None  # another process's
    for bad in ({"NOTIFY_SOCKET": "relative"}, {"NOTIFY_SOCKET": "/run/x", "WATCHDOG_USEC": "soon"},
                {"NOTIFY_SOCKET": "/run/x", "WATCHDOG_USEC": "0"}):
        with pytest.raises(ValueError, match=r"NOTIFY_SOCKET|WATCHDOG_USEC"):
            notifier_from_env(bad)


# ---- the loop: READY after warm-up, WATCHDOG from the heartbeat only ------------------------------

class HangableBus:
    """Makes ``bus.recv`` block while :attr:`hang` is set (a loop stuck in a call)."""

    def __init__(self, bus: object) -> None:
        self.hang = threading.Event()
        self.released = threading.Event()
        real = bus.recv  # type: ignore[attr-defined]

        def recv(timeout: float | None = None) -> object:
            while self.hang.is_set():
                self.released.wait(0.05)
            return real(timeout=timeout)

        bus.recv = recv  # type: ignore[attr-defined]


@pytest.mark.parametrize("listen_only", [False, True])
def test_loop_pings_from_its_heartbeat_and_stops_when_it_hangs_or_stops(
        notify_socket: NotifySocket, listen_only: bool) -> None:
    from bridge.bus import open_bus

    channel = f"virtual:notify-{uuid.uuid4().hex[:8]}"
    bus = open_bus(channel, contract=CONTRACT, kinds=("SENSOR",))
    monitor = open_bus(channel, contract=CONTRACT)
    hang = HangableBus(bus)
    cfg = ControllerConfig(status_period_s=0.05, listen_only=listen_only)
    notifier = SystemdNotifier(str(notify_socket.path), watchdog_usec=100_000)  # a ping per >= 25 ms
    loop = ControlLoop(cfg, CONTRACT, bus, notifier=notifier)
    stop = threading.Event()
    th = threading.Thread(target=loop.run, kwargs={"stop_event": stop}, daemon=True)
    th.start()
    try:
        assert _wait(lambda: len(notify_socket.lines("WATCHDOG=1")) >= 5), notify_socket.messages
        ready = notify_socket.lines("READY=1")
        assert len(ready) == 1 and ready[0] < notify_socket.lines("WATCHDOG=1")[0]
        hang.hang.set()  # the loop is stuck in recv: its thread lives, the pings must stop
        time.sleep(0.2)
        t_hung = time.monotonic()
        time.sleep(0.4)
        assert th.is_alive() and notify_socket.lines("WATCHDOG=1", since=t_hung) == []
        hang.hang.clear()
        hang.released.set()
        t_back = time.monotonic()
        assert _wait(lambda: len(notify_socket.lines("WATCHDOG=1", since=t_back)) >= 2)
    finally:
        stop.set()
        th.join(timeout=10.0)
    assert not th.is_alive()
    time.sleep(0.3)
    # datagrams arrive in the order they were sent (the reader's arrival stamps may lag under load):
    # once the loop said STOPPING=1 it sends nothing more, no ping in particular
    order = [text for _, text in list(notify_socket.messages)]
    stopping = [i for i, text in enumerate(order) if "STOPPING=1" in text.splitlines()]
    assert len(stopping) == 1, order
    assert order[stopping[0] + 1:] == [], order
    statuses = []
    while (msg := monitor.recv(0.0)) is not None:
        if msg.arbitration_id == CONTRACT.frame_id("CTRL_STATUS", 0):
            statuses.append(msg)
    assert (statuses == []) == listen_only  # listen-only: pings, but not one frame sent
    bus.shutdown()
    monitor.shutdown()


def test_mrhil_control_under_a_notify_socket(notify_socket: NotifySocket) -> None:
    env = {**os.environ, "NOTIFY_SOCKET": str(notify_socket.path), "WATCHDOG_USEC": "1000000"}
    proc = subprocess.run(
        [sys.executable, "-m", "bridge", "control", "--bus", f"virtual:svc-{uuid.uuid4().hex[:6]}",
         "--duration", "1.0", "--json"], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert _wait(lambda: len(notify_socket.lines("STOPPING=1")) == 1, timeout=2.0)
    ready, pings = notify_socket.lines("READY=1"), notify_socket.lines("WATCHDOG=1")
    assert len(ready) == 1 and len(pings) >= 3 and ready[0] < pings[0]  # 1 s at one per >= 0.25 s
    assert max(b - a for a, b in itertools.pairwise(pings)) < 1.0  # inside every watchdog interval
