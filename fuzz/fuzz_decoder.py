"""atheris harness: the ``decoder`` target of ``fuzz/targets.py`` (see fuzz/README.md)."""

from harness import run

if __name__ == "__main__":
    run("decoder")
