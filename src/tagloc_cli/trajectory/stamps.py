"""Stamps: the seconds written in trajectory files to integer nanoseconds and back, exactly.

Stamps are parsed from the text into integer nanoseconds exactly (no float round trip), so a stamp
written as ``12.000000001`` stays distinct from ``12.0``.
"""

from __future__ import annotations

from decimal import Decimal, InvalidOperation

NS_PER_S = 1_000_000_000


def parse_stamp_ns(text: str) -> int:
    """Seconds as written (``"1700000000.123456789"``, ``"12"``, ``"1.5e3"``) to integer ns,
    exactly; more than 9 decimals are rounded half to even. Raises ValueError."""
    s = text.strip()
    head, dot, frac = s.partition(".")
    if (
        frac.isdigit() or (dot and frac == "")
    ) and (head.isdigit() or (head[:1] in "+-" and head[1:].isdigit())):
        neg = head.startswith("-")
        whole = int(head.lstrip("+-") or "0")
        if len(frac) <= 9:
            ns = whole * NS_PER_S + int(frac.ljust(9, "0") or "0")
        else:
            ns = int((Decimal(s.lstrip("+-")) * NS_PER_S).to_integral_value())
        return -ns if neg else ns
    if dot == "" and (s.isdigit() or (s[:1] in "+-" and s[1:].isdigit())):
        return int(s) * NS_PER_S
    try:
        d = Decimal(s)
    except InvalidOperation:
        raise ValueError(f"not a number: {text!r}") from None
    if not d.is_finite():
        raise ValueError(f"not a finite number: {text!r}")
    return int((d * NS_PER_S).to_integral_value())


def format_stamp_s(stamp_ns: int) -> str:
    """Integer ns to seconds with 9 decimals, exact (``-1`` -> ``"-0.000000001"``)."""
    stamp_ns = int(stamp_ns)
    sign = "-" if stamp_ns < 0 else ""
    sec, nsec = divmod(abs(stamp_ns), NS_PER_S)
    return f"{sign}{sec}.{nsec:09d}"
