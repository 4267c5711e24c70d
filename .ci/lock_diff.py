"""Name the installed packages whose versions differ from a pip-compile lock file.

``python .ci/lock_diff.py requirements.lock`` prints one line per package that is
installed at another version than the lock's, is locked but missing, or is installed
but not in the lock (mwl itself aside), and prints nothing else. It reads the
environment of the interpreter that runs it. Exit status 0 always: it reports, the
caller decides.
"""

from __future__ import annotations

import re
import sys
from importlib.metadata import distributions
from pathlib import Path

from packaging.utils import canonicalize_name
from packaging.version import Version


def locked(path: Path) -> dict[str, str]:
    """``name -> version`` of every ``name==version`` line of the lock."""
    pins = {}
    for line in path.read_text().splitlines():
        match = re.match(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;#]+)", line)
        if match:
            pins[canonicalize_name(match[1])] = match[2]
    return pins


def installed() -> dict[str, str]:
    """``name -> version`` of every distribution this interpreter sees."""
    return {canonicalize_name(d.metadata["Name"]): d.version for d in distributions() if d.metadata["Name"]}


def differences(pins: dict[str, str], present: dict[str, str]) -> list[str]:
    """One line per package that differs; a local build label (``+cpu``) is not a difference."""
    lines = []
    for name in sorted(set(pins) | set(present) - {"mwl"}):
        want, have = pins.get(name), present.get(name)
        if want is None:
            lines.append(f"{name}: {have} installed, not in the lock")
        elif have is None:
            lines.append(f"{name}: locked {want}, not installed")
        elif Version(have).public != Version(want).public:
            lines.append(f"{name}: locked {want}, installed {have}")
    return lines


if __name__ == "__main__":
    for line in differences(locked(Path(sys.argv[1])), installed()):
        print(f"  {line}")
