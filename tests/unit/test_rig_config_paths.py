"""Relative paths in a rig config resolve against the config file's directory (issue 14), and the
journal's config digest does not depend on the working directory nor on where the file lies."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import yaml

from needlerig.errors import ConfigError
from needlerig.procedure.journal import config_digest
from needlerig.rig_config import load_rig_config, rig_config_from_mapping
from needlerig.service.daemon import _digest_view

CONFIG = {
    "camera": {"source": "folder", "folder": "frames",
               "calibration": {"kind": "file", "file": "cal/camera.yaml"}},
    "journal": {"path": "state/journal.jsonl"},
    "control": {"socket_path": "ctl.sock"},
}


def _write(directory: Path, data=CONFIG) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "rig.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_relative_paths_resolve_against_the_config_directory(tmp_path: Path, monkeypatch) -> None:
    path = _write(tmp_path / "conf")
    monkeypatch.chdir(tmp_path)
    c = load_rig_config(Path("conf") / "rig.yaml")  # a relative config path too
    base = (tmp_path / "conf").resolve()
    assert c.journal.path == str(base / "state/journal.jsonl")
    assert c.control.socket_path == str(base / "ctl.sock")
    assert c.camera.folder == str(base / "frames")
    assert c.camera.calibration.file == str(base / "cal/camera.yaml")
    assert dict(c.as_written) == {"journal.path": "state/journal.jsonl", "control.socket_path": "ctl.sock",
                                  "camera.folder": "frames", "camera.calibration.file": "cal/camera.yaml"}
    monkeypatch.chdir("/")
    assert load_rig_config(path.resolve()) == c


def test_absolute_paths_urls_and_the_bus_port_are_kept(tmp_path: Path) -> None:
    data = {"bus": {"port": "socket://127.0.0.1:5000"},
            "camera": {"source": "url", "url": "http://127.0.0.1:8/snapshot.png"},
            "journal": {"path": "/var/lib/needlerig/journal.jsonl"}}
    c = load_rig_config(_write(tmp_path, data))
    assert c.bus.port == "socket://127.0.0.1:5000" and c.camera.url == "http://127.0.0.1:8/snapshot.png"
    assert c.journal.path == "/var/lib/needlerig/journal.jsonl" and c.as_written == ()
    data["camera"]["url"] = "clip.mp4"  # a file without a scheme is a path
    assert load_rig_config(_write(tmp_path, data)).camera.url == str(tmp_path.resolve() / "clip.mp4")


def test_the_digest_is_the_same_from_any_directory_and_as_before(tmp_path: Path, monkeypatch) -> None:
    a = load_rig_config(_write(tmp_path / "a"))
    monkeypatch.chdir(tmp_path / "a")
    b = load_rig_config(_write(tmp_path / "b" / "deeper"))
    assert a.camera.calibration.file != b.camera.calibration.file
    assert config_digest(_digest_view(a)) == config_digest(_digest_view(b))
    # the digest a journal written before this change holds: the calibration as written
    raw = rig_config_from_mapping(CONFIG)
    before = {"axes": raw.axes, "procedure": raw.procedure, "calibration": raw.camera.calibration}
    assert config_digest(_digest_view(a)) == config_digest(before)
    assert os.getcwd() == str((tmp_path / "a").resolve())


@pytest.mark.parametrize("view, message", [
    ({"http": "0.0.0.0:8080"}, "not a loopback address"),
    ({"http": "8080"}, "expected HOST:PORT"),
    ({"http": "127.0.0.1:8080", "fps": 0}, "fps"),
])
def test_view_section_is_checked(view, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        rig_config_from_mapping({"view": view, "control": {"token": "x" * 16}})


def test_view_needs_a_token_and_remote_needs_the_option() -> None:
    with pytest.raises(ConfigError, match="needs control.token"):
        rig_config_from_mapping({"view": {"http": "127.0.0.1:8080"}})
    c = rig_config_from_mapping({"view": {"http": "0.0.0.0:8080", "allow_remote": True},
                                 "control": {"token": "x" * 16}})
    assert c.view.address == ("0.0.0.0", 8080)
    v6 = rig_config_from_mapping({"view": {"http": "[::1]:0"}, "control": {"token": "x" * 16}})
    assert v6.view.address == ("::1", 0)
