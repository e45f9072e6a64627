"""Scenario files: a :class:`~drivers.scenarios.Scenario` as TOML, both ways (issue 14 item 9).

Every field of the scenario dataclasses, under the same names: scalars at the top, one table per
nested dataclass (``[bin]``, ``[flow]``, ``[pulsation]``, ...), arrays of tables for the
episodes (``[[quakes]]``, ``[[stiffness_losses]]``, ``[[sensor_faults]]``). A missing field takes
its dataclass default (``bin`` has none: it is required); ``[feed]`` absent means no conveyor.
TOML has no null: an optional field whose default is a number is switched off with the string
``"none"`` (``[gate] first_open_s = "none"``: the gate stays closed). Errors name the file and
the field (``flow.beverloo_c: expected a number, got 'fast'``).

    siloquake sim --dump-scenario model-400 > mybin.toml     # start from a built-in
    siloquake sim --scenario mybin.toml                       # or record --from-sim / demo
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import tomllib
import types
import typing
from typing import Any

from drivers.scenarios import Scenario, ScenarioError

NONE = "none"
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]{0,79}")


class ScenarioFileError(ScenarioError):
    """A scenario file that cannot be read or does not describe a valid scenario."""

    template = "scenario file {subject}: {reason}"

    def __init__(self, path: str, field: str, problem: str) -> None:
        super().__init__(path, f"{field}: {problem}" if field else problem)
        self.path, self.field, self.problem = path, field, problem
        self.args = (path, field, problem)  # so it pickles with its own signature


def is_scenario_path(name: str) -> bool:
    """True if ``name`` means a file rather than a built-in scenario name."""
    return name.endswith(".toml") or os.sep in name or (os.altsep or os.sep) in name


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _optional_inner(tp: Any) -> Any | None:
    """X for ``X | None``, else None."""
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0]
    return None


def _convert(value: Any, tp: Any, field: str, path: str) -> Any:
    def bad(problem: str) -> ScenarioFileError:
        return ScenarioFileError(path, field, problem)

    inner = _optional_inner(tp)
    if inner is not None:
        if value == NONE:
            return None
        return _convert(value, inner, field, path)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise bad(f"expected a table, got {value!r}")
        return _build(tp, value, field, path)
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise bad(f"expected an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            elems = [args[0]] * len(value)
        elif len(value) != len(args):
            raise bad(f"expected an array of {len(args)} values, got {value!r}")
        else:
            elems = list(args)
        return tuple(
            _convert(v, e, f"{field}[{i}]", path)
            for i, (v, e) in enumerate(zip(value, elems, strict=True))
        )
    if tp is bool:
        if not isinstance(value, bool):
            raise bad(f"expected true or false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad(f"expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad(f"expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise bad(f"expected a string, got {value!r}")
        return value
    raise bad(f"unsupported field type {tp!r}")  # pragma: no cover - dataclasses are ours


def _build(cls: type, table: dict[str, Any], prefix: str, path: str) -> Any:
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(table) - set(names))
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ScenarioFileError(
            path, f"{where}{unknown[0]}", f"unknown field; {cls.__name__} has {', '.join(names)}"
        )
    kwargs = {}
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        if f.name in table:
            kwargs[f.name] = _convert(table[f.name], hints[f.name], key, path)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ScenarioFileError(path, key, "missing (required)")
    try:
        return cls(**kwargs)
    except ScenarioFileError:
        raise
    except (ValueError, TypeError) as exc:
        raise ScenarioFileError(path, prefix, str(exc)) from None


def scenario_from_dict(data: dict[str, Any], path: str = "<dict>") -> Scenario:
    """A validated :class:`Scenario` from a parsed TOML document (field-named errors)."""
    data = dict(data)
    if "name" not in data:
        data["name"] = os.path.splitext(os.path.basename(path))[0]
    data.setdefault("description", f"scenario file {os.path.basename(path)}")
    name = data["name"]
    # the name goes into file names (demo) and the run metadata: keep it a plain word
    if not (isinstance(name, str) and _NAME.fullmatch(name)):
        raise ScenarioFileError(path, "name", f"must match {_NAME.pattern}, got {name!r}")
    return _build(Scenario, data, "", path)


def load_scenario_file(path: str) -> Scenario:
    """Read and validate a scenario TOML file; :class:`ScenarioFileError` names what is wrong."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as exc:
        raise ScenarioFileError(path, "", f"cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioFileError(path, "", f"not valid TOML: {exc}") from None
    return scenario_from_dict(data, path)


def _scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, tuple):
        return "[" + ", ".join(_scalar(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")  # pragma: no cover


def _fields(obj: Any) -> tuple[list[tuple[str, str]], list[tuple[str, Any]], list[tuple[str, Any]]]:
    """(scalar lines, sub-tables, arrays of tables) of one dataclass instance."""
    scalars, tables, arrays = [], [], []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if v is None:
            if f.default is not None:  # switched off against a non-None default
                scalars.append((f.name, json.dumps(NONE)))
            continue
        if dataclasses.is_dataclass(v):
            tables.append((f.name, v))
        elif isinstance(v, tuple) and v and dataclasses.is_dataclass(v[0]):
            arrays.append((f.name, v))
        elif isinstance(v, tuple) and not v and f.name in ("quakes", "stiffness_losses",
                                                              "sensor_faults"):  # fmt: skip
            continue
        else:
            scalars.append((f.name, _scalar(v)))
    return scalars, tables, arrays


def scenario_to_toml(s: Scenario) -> str:
    """``s`` as a TOML document that :func:`load_scenario_file` reads back to an equal
    Scenario (every field written, including the defaults, as a template to edit)."""
    out = [f"# siloquake scenario {s.name}: every field of drivers/scenarios.py, SI units"]
    scalars, tables, arrays = _fields(s)
    out += [f"{k} = {v}" for k, v in scalars]
    for name, obj in tables:
        sub_scalars, sub_tables, _ = _fields(obj)
        out += ["", f"[{name}]"] + [f"{k} = {v}" for k, v in sub_scalars]
        if sub_tables:  # pragma: no cover - no deeper nesting in Scenario
            raise TypeError("nested tables below the second level are not supported")
    for name, items in arrays:
        for obj in items:
            sub_scalars, _, _ = _fields(obj)
            out += ["", f"[[{name}]]"] + [f"{k} = {v}" for k, v in sub_scalars]
    return "\n".join(out) + "\n"
