"""Stable port names for emulators: symbolic links in a folder to their pseudo-terminals.

An emulator's pty is a new ``/dev/pts/N`` every time it starts, so a station file naming that
path breaks when the emulators restart. ``fes-station devices emulate --link-dir DIR``
publishes one link per emulator, ``DIR/<role>`` (``stimulator``, ``emg``, ``imu``,
``angle_encoder``; the emulator's name instead, e.g. ``DIR/rehastim1``, when two emulators
stand in for the same role), pointing at its current pty. A station file names the links
(``port = "DIR/emg"``) and survives a restart: the next run points them at its new ptys, and a
driver that re-opens its port (devices.reconnect) finds the restarted device under the same
name. Each link is replaced atomically (a new link renamed over the old), so an opener sees
the old pty or the new one, never no file; a path in the way that is not a link is refused.
The links are removed on a normal exit; a killed process leaves them pointing at ptys that
are gone (opening one then fails like an unplugged device) until the next run replaces them.
"""

from __future__ import annotations

import contextlib
import os
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

from devices.emulator_registry import RunningEmulator


class LinkDirError(ValueError):
    """The link folder cannot hold the links (the message names the path and why)."""


def link_name(item: RunningEmulator, running: Iterable[RunningEmulator]) -> str:
    """The link's file name: the role, or the emulator's name when its role is shared."""
    roles = Counter(other.role for other in running)
    return item.role if roles[item.role] == 1 else item.name


def publish_links(running: list[RunningEmulator], directory: Path) -> dict[str, Path]:
    """Point ``directory/<link_name>`` at each emulator's pty; returns emulator name → link."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise LinkDirError(f"{directory}: cannot create it: {error.strerror}") from None
    links: dict[str, Path] = {}
    try:
        for item in running:
            link = directory / link_name(item, running)
            links[item.name] = _replace_link(link, item.port)
    except LinkDirError:
        remove_links(links.values())  # all or nothing
        raise
    return links


def _replace_link(link: Path, target: str) -> Path:
    if os.path.lexists(link) and not link.is_symlink():
        raise LinkDirError(f"{link}: exists and is not a link; remove it or choose another")
    staging = link.with_name(f".{link.name}.new")
    with contextlib.suppress(FileNotFoundError):
        staging.unlink()
    try:
        os.symlink(target, staging)
        os.replace(staging, link)
    except OSError as error:
        raise LinkDirError(f"{link}: cannot link it: {error.strerror}") from None
    return link


def remove_links(links: Iterable[Path]) -> None:
    """Remove published links (those already gone are fine)."""
    for link in links:
        with contextlib.suppress(FileNotFoundError):
            link.unlink()
