"""``scripts/check_install_space.py``: ``make install`` stops before creating .venv on a disk too full to hold it."""

import shutil
from collections import namedtuple

Usage = namedtuple("Usage", "total used free")


def test_a_full_disk_stops_the_install_naming_what_is_free_and_what_it_needs(load_script, monkeypatch, capsys):
    check = load_script("check_install_space")
    monkeypatch.setattr(shutil, "disk_usage", lambda folder: Usage(0, 0, 300 * 2**20))
    assert check.main() == 1
    err = capsys.readouterr().err
    assert "300 MiB free" in err and f"{check.NEED_MIB:,} MiB" in err and "Free some space" in err


def test_enough_space_lets_the_install_go_on_silently(load_script, monkeypatch, capsys):
    check = load_script("check_install_space")
    monkeypatch.setattr(shutil, "disk_usage", lambda folder: Usage(0, 0, check.NEED_MIB * 2**20))
    assert check.main() == 0
    assert capsys.readouterr().err == ""
