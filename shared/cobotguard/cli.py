"""``cobotguard <command> [args]``: one entry point for every service, tool and pipeline.

Each command is a ``module:function`` taking ``argv`` (list of strings) and returning an exit code. The
modules are imported only when their command runs, so ``cobotguard --help`` stays fast and a service
never pulls in another one's dependencies (torch, viser, ...). The services are the nodes of the process
graph (:data:`cobotguard.graph.NODES`, pure data): a planned node becomes a command when its module lands.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import logging
import os
import re
import signal
import sys
import threading

from cobotguard.graph import NODES

COMMANDS: dict[str, tuple[str, str]] = {
    **{n.name: (n.command, n.what) for n in NODES},
    "launch": ("cobotguard.launch:main", "run the whole system locally (what `make demo` does)"),
    "eval": ("cobotguard.eval:main", "evaluate a controller on scenarios in the MuJoCo sim"),
    "collect": ("cobotguard_train.collect:main", "collect perception / critic training data in the batched torch sim"),
    "train": ("cobotguard_train.cli:main", "train a learned component (perception; `cobotguard train --help`)"),
    "send": ("cobotguard.tools.send:main", "send a JSON command (goal, mode, tool, stop, scenario)"),
    "status": ("cobotguard.tools.send:status_main", "print the status queryable"),
    "play": ("cobotguard.tools.play:main", "play a scenario on the running system (sim + goal path)"),
    "health": ("cobotguard.tools.health:main", "exit 0 iff a service's liveliness token is up (healthchecks)"),
    "bench-latency": ("cobotguard.bench.latency:main", "bus latency benchmark of the running system"),
    "gen-robot": ("cobotguard.robot.gen:main", "regenerate indy7.urdf / indy7.xml from the robot table"),
    "calibrate-camera": ("cobotguard.tools.calibrate_camera:main",
                         "camera-to-base calibration (ArUco on the flange): capture, solve, check"),
    "record": ("cobotguard_services.recorder.main:record_main", "record the bus to MCAP now (Ctrl-C stops)"),
    "replay": ("cobotguard.record.replay:main", "publish an MCAP recording back onto the keys"),
    "rerun": ("cobotguard.record.rerun_log:main", "rerun view (live or .rrd) of the bus or of an MCAP file"),
    "hz": ("cobotguard.record.tools:hz_main", "rate and jitter of a key"),
    "echo": ("cobotguard.record.tools:echo_main", "decode and print the messages of a key"),
    "list": ("cobotguard.record.tools:list_main", "keys seen on the bus with their types and rates"),
    "recover": ("cobotguard.record.writer:recover_main", "rewrite a killed recording as an indexed MCAP file"),
}


def _planned() -> set[str]:
    """Graph nodes whose service module has not landed (no command yet)."""
    return {n.name for n in NODES if not n.available()}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    planned = _planned()
    rows = "\n".join(f"  {n.ljust(width)}  {d}" for n, (_, d) in COMMANDS.items() if n not in planned)
    return f"usage: cobotguard <command> [args]\n\ncommands:\n{rows}\n"


def setup_logging() -> None:
    logging.basicConfig(
        level=os.environ.get("COBOTGUARD_LOG", "INFO").upper(),
        format="%(asctime)s %(levelname).1s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )


EXIT_BROKEN_PIPE = 128 + signal.SIGPIPE  # what a shell reports for a tool that SIGPIPE ended


class _PipeGuard:
    """``sys.stdout`` while a command runs, so every command is pipe-clean (``cobotguard status | head``).

    When the reader of the pipe has gone, stdout is pointed at /dev/null (Python's recipe for EPIPE in the
    ``signal`` module's docs: neither the flush at exit nor a later print raises again) and the command
    stops as on Ctrl-C: at once where the main thread wrote, through SIGINT where another thread did
    (``echo`` prints from Zenoh's callback threads), so a tool that runs until Ctrl-C ends too. Not SIGPIPE's
    default action: that would also kill a service whose socket (a browser's websocket) drops."""

    def __init__(self, stream):
        self._stream, self.broken = stream, False

    def __getattr__(self, name: str):
        return getattr(self._stream, name)

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._broke()
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._broke()

    def _broke(self) -> None:
        first, self.broken = not self.broken, True
        if first:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._stream.fileno())
            os.close(devnull)
        if threading.current_thread() is threading.main_thread():
            raise BrokenPipeError("stdout: the reading end of the pipe is closed")
        if first:
            try:
                signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)
            except ProcessLookupError:  # the main thread has ended already: nothing left to stop
                pass


def main(argv: list[str] | None = None) -> int:
    """Run ``cobotguard <command>``; exit code 141 (quietly) when stdout's reader has gone."""
    stdout = sys.stdout
    guard = sys.stdout = _PipeGuard(stdout)
    try:
        code = _run(sys.argv[1:] if argv is None else argv)
        guard.flush()  # here, not at exit, where a broken pipe would print a traceback
    except BrokenPipeError:
        code = EXIT_BROKEN_PIPE
    except KeyboardInterrupt:
        if not guard.broken:
            raise
        code = EXIT_BROKEN_PIPE
    finally:
        sys.stdout = stdout
    return EXIT_BROKEN_PIPE if guard.broken else code


def _run(args: list[str]) -> int:
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"cobotguard: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    node = next((n for n in NODES if n.name == name), None)
    if node is not None and not node.available():
        print(f"cobotguard: {name} is a planned node of the graph; services/{name}/main.py does not exist yet",
              file=sys.stderr)
        return 2
    module, func = COMMANDS[name][0].split(":")
    setup_logging()
    if node is not None:  # before the import: every thread the service starts inherits it
        from cobotguard import priority

        try:
            priority.apply(name, node.nice)
        except ValueError as e:
            print(f"cobotguard {name}: {e}", file=sys.stderr)
            return 2
    try:
        entry = getattr(importlib.import_module(module), func)
    except ModuleNotFoundError as e:  # an optional dependency (torch, viser, ...) that this install left out
        missing = (e.name or "").split(".")[0]
        if missing in ("", "cobotguard", "cobotguard_services", "cobotguard_train"):
            raise
        extra = _extra_providing(missing)
        hint = f"install the {extra!r} extra: pip install -e '.[{extra}]'" if extra else "see pyproject.toml"
        print(f"cobotguard {name}: needs the Python package {missing!r}, which is not installed; {hint}",
              file=sys.stderr)
        return 2
    return int(entry(rest) or 0)


def _extra_providing(module: str) -> str | None:
    """The optional extra of this package (pyproject.toml) whose requirement provides ``module``, if any."""
    try:
        requires = importlib.metadata.requires("cobotguard") or []
    except importlib.metadata.PackageNotFoundError:
        return None
    for req in requires:
        m = re.match(r"([A-Za-z0-9_.-]+).*extra == \"(\w+)\"", req)
        if m and re.split(r"[-_.]", m.group(1).lower())[0] == module.lower():  # warp-lang -> warp, rerun-sdk -> rerun
            return m.group(2)
    return None


if __name__ == "__main__":
    raise SystemExit(main())
