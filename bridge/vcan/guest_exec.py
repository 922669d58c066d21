"""Runs inside the UML guest (stdlib only): the caller's command, environment and cwd, then the rc file.

Usage (from ``guest_init.sh``): ``python -I -S exec.py RUN_DIR``. ``RUN_DIR/spec.json`` holds
``argv``, ``env`` and ``cwd``; the exit status goes to ``RUN_DIR/rc`` (temp file + rename +
sync, so the host never reads a half-written one). A command killed by signal N reports 128 + N.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time


def main(run_dir: str) -> int:
    with open(os.path.join(run_dir, "spec.json"), encoding="utf-8") as fh:
        spec = json.load(fh)
    try:
        os.chdir(spec["cwd"])
    except OSError as err:
        print(f"mrhil-vcan: cannot enter {spec['cwd']!r} in the guest: {err}", flush=True)
        rc = 1
    else:
        print(f"@@mrhil-vcan:exec@@ {time.time_ns()}", flush=True)
        try:
            proc = subprocess.run(spec["argv"], env=spec["env"], stdin=subprocess.DEVNULL, check=False)
            rc = proc.returncode if proc.returncode >= 0 else 128 - proc.returncode
        except FileNotFoundError as err:
            print(f"mrhil-vcan: command not found in the guest: {err}", flush=True)
            rc = 127
        except OSError as err:
            print(f"mrhil-vcan: cannot run {spec['argv'][0]!r} in the guest: {err}", flush=True)
            rc = 126
    sys.stdout.flush()
    staged = os.path.join(run_dir, "rc.tmp")
    with open(staged, "w", encoding="ascii") as fh:
        fh.write(f"{rc}\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(staged, os.path.join(run_dir, "rc"))
    os.sync()
    print(f"@@mrhil-vcan:done@@ {rc}", flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
