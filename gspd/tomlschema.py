"""TOML files checked against schemas written as data.

Every error names the file, the dotted key and the reason (with the allowed range or choices), so a
lab engineer can fix a config or scenario file without reading code. Unknown keys are errors: a
typo must never silently fall back to a default.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

EXIT_CONFIG = 78  # sysexits.h EX_CONFIG; systemd's RestartPreventExitStatus names it


class ConfigError(Exception):
    """A file, a key and a reason."""

    def __init__(self, file: str | Path, key: str, reason: str):
        super().__init__(f"{file}: {key}: {reason}")
        self.file, self.key, self.reason = str(file), key, reason


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED = _Required()


@dataclass(frozen=True)
class Field:
    """One scalar key: its type, default, and bounds (inclusive) or choices."""

    kind: type
    default: Any = REQUIRED
    lo: float | None = None
    hi: float | None = None
    choices: tuple | None = None
    doc: str = ""


@dataclass(frozen=True)
class Table:
    fields: Mapping[str, "Field | Table | ArrayOf"]
    doc: str = ""


@dataclass(frozen=True)
class ArrayOf:
    """An array of tables (`[[name]]`), each checked against `table`."""

    table: Table
    doc: str = ""


def _describe(f: Field) -> str:
    if f.kind is list:
        return "array of strings, or one string with comma-separated items"
    if f.kind is tuple:
        return f"[min, max] with {f.lo} <= min <= max <= {f.hi}"
    if f.choices is not None:
        return "one of " + ", ".join(repr(c) for c in f.choices)
    if f.lo is not None and f.hi is not None:
        return f"{f.kind.__name__} in [{f.lo}, {f.hi}]"
    if f.lo is not None:
        return f"{f.kind.__name__} >= {f.lo}"
    if f.hi is not None:
        return f"{f.kind.__name__} <= {f.hi}"
    return f.kind.__name__


def _scalar(value: Any, f: Field, file: str, key: str) -> Any:
    if f.kind is list:  # strings: a TOML array, or one comma-separated string
        if isinstance(value, str):
            return [v.strip() for v in value.split(",") if v.strip()]
        if isinstance(value, list) and all(isinstance(v, str) for v in value):
            return [v.strip() for v in value if v.strip()]
        raise ConfigError(file, key, f"must be {_describe(f)}, got {type(value).__name__} {value!r}")
    if f.kind is tuple:  # a closed interval [min, max] inside [lo, hi]
        nums = isinstance(value, (list, tuple)) and len(value) == 2 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
        if not nums or not f.lo <= value[0] <= value[1] <= f.hi:
            why = "inverted" if nums and value[0] > value[1] else "out of range" if nums else "not two numbers"
            raise ConfigError(file, key, f"must be {_describe(f)}, got {value!r} ({why})")
        return (float(value[0]), float(value[1]))
    ok = isinstance(value, f.kind) and not (f.kind is int and isinstance(value, bool))
    if f.kind is float and isinstance(value, int) and not isinstance(value, bool):
        value, ok = float(value), True
    if not ok:
        raise ConfigError(file, key, f"must be {_describe(f)}, got {type(value).__name__} {value!r}")
    if f.kind is float and not math.isfinite(value):
        raise ConfigError(file, key, f"must be finite, got {value!r}")
    if f.choices is not None and value not in f.choices:
        raise ConfigError(file, key, f"must be {_describe(f)}, got {value!r}")
    if (f.lo is not None and value < f.lo) or (f.hi is not None and value > f.hi):
        raise ConfigError(file, key, f"must be {_describe(f)}, got {value!r}")
    return value


def validate(data: Mapping[str, Any], spec: Table, file: str | Path, prefix: str = "") -> dict[str, Any]:
    """Check `data` against `spec`; return a plain dict with every default filled in."""
    file = str(file)
    if not isinstance(data, Mapping):
        raise ConfigError(file, prefix.rstrip(".") or "<top>", f"must be a table, got {type(data).__name__}")
    unknown = sorted(set(data) - set(spec.fields))
    if unknown:
        raise ConfigError(file, prefix + unknown[0], "unknown key (allowed: " + ", ".join(sorted(spec.fields)) + ")")
    out: dict[str, Any] = {}
    for name, sub in spec.fields.items():
        key = prefix + name
        if isinstance(sub, Table):
            out[name] = validate(data.get(name, {}), sub, file, key + ".")
        elif isinstance(sub, ArrayOf):
            items = data.get(name, [])
            if not isinstance(items, list):
                raise ConfigError(file, key, f"must be an array of tables ([[{key}]]), got {type(items).__name__}")
            out[name] = [validate(item, sub.table, file, f"{key}[{i}].") for i, item in enumerate(items)]
        elif name in data:
            out[name] = _scalar(data[name], sub, file, key)
        elif sub.default is REQUIRED:
            raise ConfigError(file, key, f"missing required key ({_describe(sub)})")
        else:
            out[name] = sub.default
    return out


def load(path: str | Path, spec: Table) -> dict[str, Any]:
    """Read and validate a TOML file; syntax and I/O errors are ConfigErrors too."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(path, "<file>", "no such file") from None
    except OSError as exc:
        raise ConfigError(path, "<file>", f"cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<syntax>", str(exc) + _quoted_line(path, str(exc))) from None
    except UnicodeDecodeError as exc:  # a binary file (a recording, an artifact) given where TOML belongs
        raise ConfigError(path, "<file>", f"not a TOML text file (byte 0x{exc.object[exc.start]:02x} at {exc.start} is not "
                                          "UTF-8)") from None
    return validate(data, spec, path)


def defaults(spec: Table) -> dict[str, Any]:
    """The spec's defaults, as validate({}) gives them."""
    return validate({}, spec, "<defaults>")


def reference(spec: Table, prefix: str = "") -> list[str]:
    """Markdown rows `| key | type/range | default | doc |` for the docs' config reference."""
    rows: list[str] = []
    for name, sub in spec.fields.items():
        key = prefix + name
        if isinstance(sub, Table):
            rows += reference(sub, key + ".")
        elif isinstance(sub, ArrayOf):
            rows.append(f"| `[[{key}]]` | array of tables | none | {sub.doc} |")
            rows += reference(sub.table, key + "[].")
        else:
            default = "required" if sub.default is REQUIRED else f"`{sub.default!r}`"
            rows.append(f"| `{key}` | {_describe(sub)} | {default} | {sub.doc} |")
    return rows


def _quoted_line(path: Path, message: str) -> str:
    """The line a TOML syntax error names, quoted (`9 Hz`, `9,5`, a missing quote are seen at once)."""
    m = re.search(r"at line (\d+), column \d+", message)
    if not m:
        return ""
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return ""
    n = int(m.group(1))
    return f": {lines[n - 1].strip()!r}" if 0 < n <= len(lines) and lines[n - 1].strip() else ""


__all__ = ["ArrayOf", "ConfigError", "EXIT_CONFIG", "Field", "REQUIRED", "Table", "defaults", "load", "reference", "validate"]

