"""Reading robot-description XML (URDF, SDF): the input forms, the parser, checked numbers.

Inputs are a path (``str`` or ``os.PathLike``), XML text (``str``, with or without an XML declaration or
a byte-order mark) or the document as ``bytes``. Files and bytes are parsed as bytes by the standard
library's expat-based ``xml.etree.ElementTree``, which honours the declared encoding and any BOM. Every
error is a :class:`~torch_cmtm.model.ModelError` that names the source (the file, or "XML text"), the
element and what is wrong, and never echoes the document.
"""
from __future__ import annotations

import math
import os
import re
import xml.etree.ElementTree as ET
from typing import List, NamedTuple, Optional

import numpy as np

from ..model import ModelError

__all__ = ["Source", "read_source", "parse_root", "local_name", "children", "first", "Numbers", "rpy_to_matrix"]

_BOM8 = b"\xef\xbb\xbf"
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_NONFINITE = {"nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity"}


class Source(NamedTuple):
    """Where a document came from: ``label`` names it in errors (``'path'`` or ``XML text``)."""
    data: object  # bytes or str
    label: str
    path: Optional[str]


def _short(s: str, n: int = 60) -> str:
    s = " ".join(s.split())
    return repr(s if len(s) <= n else s[:n] + "...")


def read_source(src, who: str) -> Source:
    """The document behind a path, XML text or bytes (see the module docstring)."""
    if isinstance(src, (bytes, bytearray, memoryview)):
        data = bytes(src)
        if data.startswith(_BOM8):
            data = data[3:]
        return Source(data.lstrip(b" \t\r\n"), "XML text", None)
    if isinstance(src, os.PathLike):
        src = os.fspath(src)
        if isinstance(src, bytes):
            src = os.fsdecode(src)
    if not isinstance(src, str):
        raise TypeError(f"{who}: expected a path, XML text (str) or bytes, got {type(src).__name__}")
    text = src.lstrip("\ufeff \t\r\n")
    if text.startswith("<"):
        return Source(text, "XML text", None)
    if "\n" in src or len(src) > 4096 or not os.path.exists(src):
        raise FileNotFoundError(f"{who}: no such file {_short(src, 200)} (pass a path, XML text or bytes)")
    if os.path.isdir(src):
        raise ModelError(f"{who}: {src!r} is a directory, not a file")
    with open(src, "rb") as fh:
        data = fh.read()
    if data.startswith(_BOM8):
        data = data[3:]
    return Source(data.lstrip(b" \t\r\n"), repr(src), src)


def parse_root(source: Source, who: str) -> ET.Element:
    """The root element of the document; malformed XML is a ModelError naming the source and position."""
    try:
        return ET.fromstring(source.data)
    except ET.ParseError as e:
        raise ModelError(f"{who}: malformed XML in {source.label}: {e}") from None
    except (ValueError, LookupError) as e:  # e.g. an unknown declared encoding
        raise ModelError(f"{who}: cannot read {source.label} as XML: {e}") from None


def local_name(tag) -> str:
    """Tag without its ``{namespace}`` (comments and processing instructions give '')."""
    if not isinstance(tag, str):
        return ""
    return tag.rsplit("}", 1)[-1]


def _ns(el: ET.Element) -> str:
    t = el.tag if isinstance(el.tag, str) else ""
    return t[:t.index("}") + 1] if t.startswith("{") else ""


def children(el: ET.Element, tag: str) -> List[ET.Element]:
    """Direct children named ``tag`` (in no namespace or in the parent's own default namespace)."""
    names = {tag, _ns(el) + tag}
    return [c for c in el if isinstance(c.tag, str) and c.tag in names]


def first(el: ET.Element, tag: str) -> Optional[ET.Element]:
    """The first direct child named ``tag`` (urdfdom's ``FirstChildElement``), or None."""
    names = {tag, _ns(el) + tag}
    for c in el:
        if isinstance(c.tag, str) and c.tag in names:
            return c
    return None


class Numbers:
    """Parsers of numeric attributes/texts that raise ModelError naming the source and the element."""

    def __init__(self, who: str, label: str):
        self.who, self.label = who, label

    def error(self, where: str, what: str) -> ModelError:
        """The ModelError ``"<who>: <source>: <where>: <what>"``."""
        return ModelError(f"{self.who}: {self.label}: {where}: {what}")

    def vector(self, text: Optional[str], n: int, where: str, default=None, finite: bool = True,
               allow_inf: bool = False) -> np.ndarray:
        """``n`` numbers separated by whitespace (``default`` when ``text`` is None)."""
        if text is None:
            if default is None:
                raise self.error(where, "missing")
            return np.array(default, dtype=np.float64).reshape(n)
        parts = text.split()
        if len(parts) != n:
            hint = " (a xacro expression? run xacro first)" if "${" in text or "$(" in text else ""
            raise self.error(where, f"expected {n} number{'s' if n > 1 else ''}, got {_short(text)}{hint}")
        out = np.empty(n)
        for i, p in enumerate(parts):
            if _NUMBER.fullmatch(p):
                out[i] = float(p)
            elif p.lower() in _NONFINITE:
                out[i] = float(p.lower().replace("infinity", "inf"))
            else:
                hint = " (a xacro expression? run xacro first)" if "${" in p or "$(" in p else ""
                raise self.error(where, f"not a number: {_short(p)}{hint}")
        if finite:
            bad = np.isnan(out) if allow_inf else ~np.isfinite(out)
            if bad.any():
                raise self.error(where, f"non-finite value {_short(text)}")
        return out

    def scalar(self, text: Optional[str], where: str, default=None, finite: bool = True,
               allow_inf: bool = False) -> float:
        """One number (``default`` when ``text`` is None)."""
        if text is None and default is not None:
            return float(default)
        return float(self.vector(text, 1, where, None, finite, allow_inf)[0])


def rpy_to_matrix(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])
