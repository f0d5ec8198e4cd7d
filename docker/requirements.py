"""Print the pinned requirements of cobotguard (and of the given extras), one per line, from pyproject.toml.

pyproject.toml stays the only place where versions are pinned: the image build installs from this list, and
`make docker-wheels` fills the host wheelhouse from the same list.

usage: python3 docker/requirements.py [PYPROJECT] [EXTRA ...]
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path


def requirements(pyproject: Path, extras: list[str]) -> list[str]:
    project = tomllib.loads(pyproject.read_text())["project"]
    out = list(project["dependencies"])
    optional = project.get("optional-dependencies", {})
    pending, seen = list(extras), set()
    while pending:
        extra = pending.pop()
        if extra in seen:
            continue
        seen.add(extra)
        if extra not in optional:
            raise SystemExit(f"requirements.py: no extra {extra!r} in {pyproject}; have {sorted(optional)}")
        for req in optional[extra]:
            # "cobotguard[learn,ui]" pulls other extras in; expand it instead of asking pip for ourselves.
            if req.startswith(project["name"] + "["):
                pending.extend(e.strip() for e in req[req.index("[") + 1 : req.index("]")].split(","))
            else:
                out.append(req)
    return list(dict.fromkeys(out))


if __name__ == "__main__":
    args = sys.argv[1:]
    path = Path(args.pop(0)) if args and args[0].endswith(".toml") else Path("pyproject.toml")
    print("\n".join(requirements(path, [e for a in args for e in a.split(",") if e])))
