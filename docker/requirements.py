"""Print the pinned requirements of cobotguard (and of the given extras), one per line, from pyproject.toml.

pyproject.toml stays the only place where versions are pinned: the image build installs from this list, and
`make docker-wheels` fills the host wheelhouse from the same list.

usage: python3 docker/requirements.py [PYPROJECT] [EXTRA ...] [--exclude NAME ...] [--no-deps | --installer]

``--no-deps``: instead, the packages of those extras that are installed with ``pip install --no-deps``
(``[tool.cobotguard.no-deps]``: a client whose own pins would downgrade the stack; none for the base).
``--installer``: the pinned installer ``make setup`` uses (``[tool.cobotguard] installer``).
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path


def _name(req: str) -> str:
    for sep in "=<>!~[; ":
        req = req.split(sep, 1)[0]
    return req.lower().replace("_", "-")


def _expand(pyproject: Path, extras: list[str]) -> tuple[dict, list[str], list[str]]:
    """(the parsed file, the extras with those they pull in, in order, the extras' own requirement lines)."""
    data = tomllib.loads(pyproject.read_text())
    project = data["project"]
    optional = project.get("optional-dependencies", {})
    pending, seen, reqs = list(extras), [], []
    while pending:
        extra = pending.pop()
        if extra in seen:
            continue
        seen.append(extra)
        if extra not in optional:
            raise SystemExit(f"requirements.py: no extra {extra!r} in {pyproject}; have {sorted(optional)}")
        for req in optional[extra]:
            # "cobotguard[learn,ui]" pulls other extras in; expand it instead of asking pip for ourselves.
            if req.startswith(project["name"] + "["):
                pending.extend(e.strip() for e in req[req.index("[") + 1 : req.index("]")].split(","))
            else:
                reqs.append(req)
    return data, seen, reqs


def requirements(pyproject: Path, extras: list[str], exclude: tuple[str, ...] = ()) -> list[str]:
    data, _seen, reqs = _expand(pyproject, extras)
    out = list(data["project"]["dependencies"]) + reqs
    drop = {_name(e) for e in exclude}
    return [r for r in dict.fromkeys(out) if _name(r) not in drop]


def no_deps(pyproject: Path, extras: list[str]) -> list[str]:
    """The ``[tool.cobotguard.no-deps]`` packages of ``extras`` (and the extras they pull in)."""
    data, seen, _reqs = _expand(pyproject, extras)
    table = data.get("tool", {}).get("cobotguard", {}).get("no-deps", {})
    return list(dict.fromkeys(r for e in seen for r in table.get(e, ())))


def installer(pyproject: Path) -> str:
    """The pinned installer of ``make setup`` (``[tool.cobotguard] installer``, e.g. ``uv==0.13.8``)."""
    data = tomllib.loads(pyproject.read_text())
    try:
        return data["tool"]["cobotguard"]["installer"]
    except KeyError:
        raise SystemExit(f"requirements.py: no [tool.cobotguard] installer in {pyproject}") from None


if __name__ == "__main__":
    args = sys.argv[1:]
    path = Path(args.pop(0)) if args and args[0].endswith(".toml") else Path("pyproject.toml")
    if "--installer" in args:
        print(installer(path))
        raise SystemExit(0)
    exclude: list[str] = []
    while "--exclude" in args:
        i = args.index("--exclude")
        exclude += [e for e in args[i + 1].split(",") if e]
        del args[i : i + 2]
    flag = "--no-deps" in args
    extras = [e for a in args if a != "--no-deps" for e in a.split(",") if e]
    print("\n".join(no_deps(path, extras) if flag else requirements(path, extras, tuple(exclude))))
