"""Keyframe ids that can carry a vehicle label, as GTSAM's ``LabeledSymbol`` does.

A keyframe id is one integer on the wire (messages, state files, JSON, the web page), so that every
consumer keeps treating it as an opaque integer. A vehicle's keyframes get the vehicle's label packed
into the high bits: ``label << INDEX_BITS | index``. Label 0 is "no vehicle", so every id MOPP has
written so far (a plain ``0, 1, 2, ...``) decodes as unlabelled and keeps its value.

Why these widths: GTSAM packs a character and a label into the top 16 bits of a 64-bit key; MOPP's
ids also travel as JSON numbers to JavaScript, which represents integers exactly only below 2**53.
So the label takes 8 bits above a 45-bit index (35 trillion keyframes per vehicle), and every id
stays below 2**53. A label is one ASCII letter (``a``-``z``, ``A``-``Z``): 52 vehicles per map, which
is the room a map merged from a small fleet needs; the namespace (shared/keys.py) names the vehicle
on the bus, the label tells its keyframes apart inside one merged map.

>>> k = labeled_id("b", 17)
>>> k, split_id(k)
(3448068464705553, ('b', 17))
>>> split_id(17)
(None, 17)
>>> format_id(k), format_id(17), parse_id("b17"), parse_id("17")
('b17', '17', 3448068464705553, 17)
"""

from __future__ import annotations

INDEX_BITS = 45
LABEL_BITS = 8
MAX_INDEX = (1 << INDEX_BITS) - 1
MAX_ID = (1 << (INDEX_BITS + LABEL_BITS)) - 1  # < 2**53: exact as a JSON/JavaScript number


def _check_label(label: str) -> int:
    if not (isinstance(label, str) and len(label) == 1 and label.isascii() and label.isalpha()):
        raise ValueError(f"a vehicle label is one ASCII letter, got {label!r}")
    return ord(label)


def labeled_id(label: str | None, index: int) -> int:
    """The keyframe id of keyframe ``index`` of vehicle ``label`` (None: no vehicle, the id is ``index``).

    >>> labeled_id(None, 5)
    5
    >>> labeled_id("a", -1)
    Traceback (most recent call last):
    ...
    ValueError: a keyframe index is 0..35184372088831, got -1
    """
    if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index <= MAX_INDEX:
        raise ValueError(f"a keyframe index is 0..{MAX_INDEX}, got {index!r}")
    if label is None:
        return index
    return _check_label(label) << INDEX_BITS | index


def split_id(key: int) -> tuple[str | None, int]:
    """``(label, index)`` of a keyframe id; the label is None for an unlabelled (plain) id.

    >>> split_id(labeled_id("Z", 0))
    ('Z', 0)
    >>> split_id(-3)
    Traceback (most recent call last):
    ...
    ValueError: a keyframe id is 0..9007199254740991, got -3
    """
    if not isinstance(key, int) or isinstance(key, bool) or not 0 <= key <= MAX_ID:
        raise ValueError(f"a keyframe id is 0..{MAX_ID}, got {key!r}")
    code, index = key >> INDEX_BITS, key & MAX_INDEX
    if code == 0:
        return None, index
    label = chr(code)
    _check_label(label)
    return label, index


def label_of(key: int) -> str | None:
    """The vehicle label of a keyframe id (None: unlabelled)."""
    return split_id(key)[0]


def format_id(key: int) -> str:
    """A keyframe id for people: ``b17`` for vehicle ``b``'s keyframe 17, ``17`` for an unlabelled one."""
    label, index = split_id(key)
    return f"{label or ''}{index}"


def parse_id(text: str) -> int:
    """The keyframe id written by :func:`format_id` (``b17`` or ``17``); ValueError with one line otherwise.

    >>> parse_id("17x")
    Traceback (most recent call last):
    ...
    ValueError: a keyframe id is digits, optionally after one vehicle letter (b17), got '17x'
    """
    body = text.strip()
    label = body[0] if body[:1].isascii() and body[:1].isalpha() else None
    digits = body[1:] if label else body
    if not (digits.isascii() and digits.isdigit() and len(digits) <= 15):
        raise ValueError(f"a keyframe id is digits, optionally after one vehicle letter (b17), got {text[:40]!r}")
    return labeled_id(label, int(digits))


__all__ = ["INDEX_BITS", "LABEL_BITS", "MAX_ID", "MAX_INDEX", "format_id", "label_of", "labeled_id", "parse_id",
           "split_id"]
