"""Stable port names for emulators: links that follow a restart, refuse what is in their way."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from devices.emulator_links import LinkDirError, link_name, publish_links, remove_links
from devices.emulator_registry import (
    RunningEmulator,
    create_emulator,
    start_emulators,
    stop_emulators,
)
from devices.razor.driver import RazorImu


def running(name: str, role: str, port: str) -> RunningEmulator:
    """A listing of an emulator at ``port`` (not started: only its name and role count)."""
    return RunningEmulator(name, role, port, create_emulator(name))


def test_a_link_is_named_after_its_role_or_after_the_emulator_when_the_role_is_shared() -> None:
    one = [running("rehastim2", "stimulator", "/dev/pts/1"), running("emg", "emg", "/dev/pts/2")]
    assert [link_name(item, one) for item in one] == ["stimulator", "emg"]
    two = [running("rehastim1", "stimulator", "/dev/pts/1"), *one]
    assert [link_name(item, two) for item in two] == ["rehastim1", "rehastim2", "emg"]


def test_links_follow_a_restart_and_a_driver_opens_the_new_device_by_the_same_name(
    tmp_path: Path,
) -> None:
    links_dir = tmp_path / "ports"  # created on demand
    first = start_emulators(["razor"])
    try:
        links = publish_links(first, links_dir)
        assert links == {"razor": links_dir / "imu"}
        assert os.readlink(links_dir / "imu") == first[0].port
    finally:
        stop_emulators(first)
    second = start_emulators(["razor"])
    try:
        publish_links(second, links_dir)  # the old link is replaced, not refused
        assert os.readlink(links_dir / "imu") == second[0].port
        imu = RazorImu(str(links_dir / "imu"))
        imu.start(2.0)
        try:
            assert imu.read_samples(1.0)
        finally:
            imu.stop()
    finally:
        stop_emulators(second)
    remove_links(links.values())
    assert not os.path.lexists(links_dir / "imu")
    assert [path.name for path in links_dir.iterdir()] == []  # no staging file left behind


def test_a_file_in_the_way_is_refused_and_nothing_is_left_half_linked(tmp_path: Path) -> None:
    (tmp_path / "imu").write_text("not a link")
    items = [running("emg", "emg", "/dev/pts/2"), running("razor", "imu", "/dev/pts/1")]
    with pytest.raises(LinkDirError, match=r"imu: exists and is not a link"):
        publish_links(items, tmp_path)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["imu"]  # emg's link removed
    assert (tmp_path / "imu").read_text() == "not a link"
