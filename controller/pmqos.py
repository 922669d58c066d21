"""A per-CPU PM QoS resume-latency limit, held for as long as this process lives.

``/dev/cpu_dma_latency`` (``RtOptions.cpu_dma_latency_us``) constrains every CPU: at 0 us all idle
CPUs poll. Each CPU also has its own limit,
``/sys/devices/system/cpu/cpuN/power/pm_qos_resume_latency_us``, which the cpuidle governor takes
together with the global one: ``"n/a"`` there means no latency at all (the CPU polls when idle),
``"0"`` no constraint, a number a limit in us. :class:`ResumeLatencyHold` writes the loop's CPUs'
limit and puts the old values back on :meth:`~ResumeLatencyHold.restore`.

Unlike the device's request, a sysfs value outlives the process that wrote it. So that a crash or a
SIGKILL cannot leave a CPU polling for good, a small guardian (``/bin/sh``, in its own session,
ignoring SIGHUP/SIGINT/SIGTERM) holds the old values and the read end of a pipe from this process:
when the pipe closes, however this process ends, it writes them back and exits.

Why per CPU (measured on this project's 2-vCPU Firecracker guest, ``benchmarks/loop.py --corners
4``, recorder process): with both vCPUs polling the host took them away in ~10 ms slices
(110-170 ms steal per 20 s, 0.23-1.1 % deadline misses); with only the loop's CPU polling the steal
was 10-30 ms and the misses 0-0.28 %.
"""

from __future__ import annotations

import contextlib
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field

CPU_RESUME_LATENCY_PATH = "/sys/devices/system/cpu/cpu{cpu}/power/pm_qos_resume_latency_us"
_NO_LATENCY = "n/a"  # the sysfs spelling of a 0 us limit ("0" there means no constraint)
# The guardian: wait for the pipe's end of file (the holder gone), then write each (path, old value).
_GUARDIAN = ('trap "" HUP INT TERM; cat >/dev/null; '
             'while [ $# -gt 1 ]; do printf %s "$2" > "$1"; shift 2; done')


def sysfs_value(latency_us: int) -> str:
    """``latency_us`` as ``pm_qos_resume_latency_us`` takes it: 0 is ``"n/a"`` (no latency)."""
    return _NO_LATENCY if latency_us == 0 else str(int(latency_us))


@dataclass
class ResumeLatencyHold:
    """Hold ``latency_us`` on ``cpus`` (:meth:`apply`); :meth:`restore` puts the old values back.

    ``applied``: one line for what is held (empty when nothing could be); ``warnings``: a line for
    each CPU refused (no such file, not permitted) or a guardian that could not start."""

    cpus: Sequence[int]
    latency_us: int
    path_template: str = CPU_RESUME_LATENCY_PATH
    applied: str = ""
    warnings: list[str] = field(default_factory=list)
    _old: list[tuple[str, str]] = field(default_factory=list)
    _guardian: subprocess.Popen[bytes] | None = None

    def apply(self) -> ResumeLatencyHold:
        """Read each CPU's value, start the guardian with them, then write ``latency_us`` (so no
        moment exists where a value is written and nobody would put it back)."""
        found: list[tuple[int, str, str]] = []  # (cpu, path, old value)
        for cpu in self.cpus:
            path = self.path_template.format(cpu=cpu)
            try:
                with open(path) as f:
                    found.append((cpu, path, f.read().strip()))
            except OSError as err:
                self._refused(cpu, path, err)
        if not found:
            return self
        try:
            self._guardian = subprocess.Popen(
                ["/bin/sh", "-c", _GUARDIAN, "sh", *(x for _, path, old in found for x in (path, old))],
                stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                close_fds=True, start_new_session=True)
        except OSError as err:
            self.warnings.append(f"cannot start the guardian of the CPU resume latency: {err}; the old "
                                 "values are restored when the loop ends, but not after a crash")
        value = sysfs_value(self.latency_us)
        held = []
        for cpu, path, old in found:
            try:
                with open(path, "w") as f:
                    f.write(value)
            except OSError as err:
                self._refused(cpu, path, err)
                continue
            self._old.append((path, old))
            held.append(cpu)
        if held:
            self.applied = f"cpu_resume_latency={self.latency_us}us cpus {held}"
        else:  # nothing written: let the guardian go now
            self.restore()
        return self

    def _refused(self, cpu: int, path: str, err: OSError) -> None:
        self.warnings.append(f"cannot set CPU {cpu}'s resume latency to {self.latency_us} us: "
                             f"{path}: {err.strerror or err}")

    def restore(self) -> None:
        """Write the old values back, then let the guardian go (it writes them once more)."""
        for path, old in self._old:
            with contextlib.suppress(OSError), open(path, "w") as f:
                f.write(old)
        self._old.clear()
        g, self._guardian = self._guardian, None
        if g is not None:
            with contextlib.suppress(OSError):
                g.stdin.close()  # type: ignore[union-attr]
            try:
                g.wait(5.0)
            except subprocess.TimeoutExpired:
                g.kill()
                g.wait()

    @property
    def guardian_pid(self) -> int | None:
        return None if self._guardian is None else self._guardian.pid
