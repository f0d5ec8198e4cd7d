"""How a service reads a bus payload: the size limit of its key first, then one parser per kind of payload,
and nothing a hostile payload can raise escapes as anything but the parser's own error.

- JSON (commands, command state, scenarios, events, query replies): :func:`load_json`, the only
  ``json.loads`` on bus payloads; ``commands.parse_*`` and ``scenario.parse_scenario_payload`` build on it.
- protobuf streams: ``messages.decode`` / ``messages.decode_stream``, which use :func:`check_size` and
  :func:`guarded` from here.

Why a catch-all: Python's parsers raise more than ``ValueError`` on hostile input (``RecursionError`` on
deep nesting, ``OverflowError`` on a 4000-digit integer, ``MemoryError``, ``TypeError`` from a validator
handed an unexpected type). Any of those leaving a callback or a worker thread kills it silently (issue 15),
so every one becomes the usual rejection: an error event, ``last_error``, and nothing moves.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from typing import TypeVar

from cobotguard.interface.keys import PAYLOAD_MAX_BYTES, TABLE

F = TypeVar("F", bound=Callable)
_REL = {attr: rel for attr, rel, *_ in TABLE}


def brief(value, n: int = 80) -> str:
    """``repr(value)`` cut to ``n`` characters: reasons quote input, and input may be 64 KiB (or unprintable)."""
    try:
        r = repr(value)
    except Exception:  # a repr deeper than the recursion limit, say
        r = f"<{type(value).__name__}>"
    return r if len(r) <= n else r[: n - 3] + "..."


def check_size(attr: str, payload, error: type[Exception], what: str | None = None) -> None:
    """Raise ``error`` if ``payload`` is over the size limit of key ``attr`` (``keys.PAYLOAD_MAX_BYTES``)."""
    limit = PAYLOAD_MAX_BYTES[attr]
    n = len(payload)
    if n > limit:
        raise error(f"{what or _REL[attr]}: payload of {n} bytes is over the limit of {limit} bytes for "
                    f"{_REL[attr]} (PAYLOAD_MAX_BYTES)")


def guarded(what: str, error: type[Exception]) -> Callable[[F], F]:
    """Decorate a parser so that anything it raises other than ``error`` is re-raised as ``error``."""

    def deco(fn: F) -> F:
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except error:
                raise
            except RecursionError:
                raise error(f"{what}: rejected, nested too deeply") from None
            except Exception as exc:  # hostile input: OverflowError, MemoryError, TypeError, KeyError, ...
                raise error(f"{what}: rejected ({type(exc).__name__}: {brief(str(exc))})") from None

        return wrapper  # type: ignore[return-value]

    return deco


def load_json(payload: bytes | str, attr: str, error: type[Exception], what: str | None = None):
    """The JSON value of a payload on key ``attr``: size limit first, then ``json.loads``; ``error`` on any
    failure, with the reason (``malformed JSON``, ``nested too deeply``, over the limit)."""
    what = what or _REL[attr]
    check_size(attr, payload, error, what)
    try:
        return json.loads(payload)
    except RecursionError:
        raise error(f"{what}: malformed JSON (nested too deeply)") from None
    except (ValueError, UnicodeDecodeError) as exc:  # JSONDecodeError, too many digits, bad UTF-8
        raise error(f"{what}: malformed JSON ({brief(str(exc), 120)})") from None
    except Exception as exc:  # MemoryError, TypeError (not bytes or str), ...
        raise error(f"{what}: malformed JSON ({type(exc).__name__}: {brief(str(exc))})") from None


def json_object(payload: bytes | str, attr: str, error: type[Exception], what: str | None = None) -> dict:
    """:func:`load_json` that also requires a JSON object."""
    obj = load_json(payload, attr, error, what)
    if not isinstance(obj, dict):
        raise error(f"{what or _REL[attr]}: expected a JSON object, got {type(obj).__name__}")
    return obj
