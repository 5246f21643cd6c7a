"""Fault injection for the COLMAP writer's all-or-nothing replacement tests."""

from __future__ import annotations

import os


def refuse_nth(monkeypatch, call: str, folder, n: int, *, by: str = "dst") -> list:
    """``sbax.io.colmap.os.<call>`` (``replace`` or ``rename``) raises PermissionError at its
    ``n``-th call whose ``by`` path (``src`` or ``dst``) lies directly in ``folder``; the others run.
    Returns the list of those calls' paths, as they happen."""
    import sbax.io.colmap as colmap

    real, seen = getattr(colmap.os, call), []

    def refuse(src, dst):
        path = dst if by == "dst" else src
        if os.path.dirname(os.fspath(path)) == str(folder):
            seen.append(path)
            if len(seen) == n:
                raise PermissionError(13, "Permission denied", os.fspath(path))
        real(src, dst)

    monkeypatch.setattr(colmap.os, call, refuse)
    return seen
