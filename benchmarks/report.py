"""Benchmark reports that write themselves into ``docs/benchmarks.md``.

Every benchmark script runs its ``main()`` inside :func:`report`::

    if __name__ == "__main__":
        with report("pnp"):
            main()

Run as usual, the script prints its figures. Run with ``--write`` (anywhere on its
command line; it is taken off before the script parses its own options), the text it
printed replaces the section between ``<!-- bench:NAME -->`` and
``<!-- /bench:NAME -->`` in ``docs/benchmarks.md``, stamped with the command, the
machine (CPU model, cores available to the process, Python, JAX) and the commit
that ran it. A run that raises writes nothing. So no figure in that page is typed:
each appears once, in the section its script wrote.
"""

from __future__ import annotations

import contextlib
import io
import os
import platform
import re
import subprocess
import sys
from pathlib import Path

__all__ = ["DOC", "machine", "publish", "report", "stamp"]

DOC = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"
"""The page the reports are written into."""


class _Tee(io.TextIOBase):
    def __init__(self, *streams):
        self.streams = streams

    def write(self, text):
        for s in self.streams:
            s.write(text)
        return len(text)

    def flush(self):
        for s in self.streams:
            s.flush()


def machine() -> str:
    """One line: CPU model, the cores this process may run on (after any pinning),
    Python and JAX versions, and the machine's load average (other work running
    beside the benchmark slows it)."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - macOS
        cores = os.cpu_count() or 1
    try:
        import jax

        jax_version = f", JAX {jax.__version__} ({jax.default_backend()})"
    except ImportError:  # pragma: no cover
        jax_version = ""
    try:
        load = f", load average {os.getloadavg()[0]:.1f} at the end"
    except OSError:  # pragma: no cover
        load = ""
    return (
        f"{model}, {cores} of {os.cpu_count()} cores, Python {platform.python_version()}"
        f"{jax_version}{load}"
    )


def _commit() -> str:
    root = DOC.parents[1]
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
        ).stdout.strip()
    except OSError:
        return "unknown"
    return (rev or "unknown") + ("+changes" if dirty else "")


def stamp(command: str) -> str:
    """The line under a report: its command, machine and commit."""
    return f"<sub>Written by `{command}` on {machine()}; commit {_commit()}.</sub>"


def publish(name: str, text: str, command: str, doc: Path = DOC) -> None:
    """Replace section ``name`` of ``doc`` with ``text`` (as a fenced block) and its
    :func:`stamp`.

    Raises:
      ValueError: ``doc`` has no ``<!-- bench:NAME -->`` … ``<!-- /bench:NAME -->``.
    """
    page = doc.read_text(encoding="utf-8")
    start, end = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
    if not pattern.search(page):
        raise ValueError(f"{doc} has no section {start} ... {end}")
    body = f"{start}\n```text\n{text.rstrip()}\n```\n{stamp(command)}\n{end}"
    doc.write_text(pattern.sub(lambda _: body, page), encoding="utf-8")


@contextlib.contextmanager
def report(name: str, doc: Path = DOC):
    """Run the body with its printed output captured; with ``--write`` on the command
    line (taken off ``sys.argv`` here), :func:`publish` it as section ``name``."""
    write = "--write" in sys.argv[1:]
    if write:
        sys.argv = [a for a in sys.argv if a != "--write"]
    command = " ".join(["python", f"benchmarks/{Path(sys.argv[0]).name}", *sys.argv[1:]])
    buffer = io.StringIO()
    stdout = sys.stdout
    sys.stdout = _Tee(stdout, buffer)
    try:
        yield
    finally:
        sys.stdout = stdout
    if write:
        publish(name, buffer.getvalue(), command, doc)
        print(f"wrote section {name!r} of {doc}")
