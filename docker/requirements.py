"""Print the pinned requirements of cobotguard (and of the given extras), one per line, from pyproject.toml.

pyproject.toml stays the only place where versions are pinned: the image build installs from this list, and
`make docker-wheels` fills the host wheelhouse from the same list.

usage: python3 docker/requirements.py [PYPROJECT] [EXTRA ...] [--exclude NAME ...]
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path


def _name(req: str) -> str:
    for sep in "=<>!~[; ":
        req = req.split(sep, 1)[0]
    return req.lower().replace("_", "-")


def requirements(pyproject: Path, extras: list[str], exclude: tuple[str, ...] = ()) -> list[str]:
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
    drop = {_name(e) for e in exclude}
    return [r for r in dict.fromkeys(out) if _name(r) not in drop]


if __name__ == "__main__":
    args = sys.argv[1:]
    path = Path(args.pop(0)) if args and args[0].endswith(".toml") else Path("pyproject.toml")
    exclude: list[str] = []
    while "--exclude" in args:
        i = args.index("--exclude")
        exclude += [e for e in args[i + 1].split(",") if e]
        del args[i : i + 2]
    print("\n".join(requirements(path, [e for a in args for e in a.split(",") if e], tuple(exclude))))
