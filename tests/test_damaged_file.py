"""Files whose HDF5 metadata is overwritten or cut: every command says so in one line.

`info` and `recover` must name the damage (never a traceback, never a bare KeyError), the
server's loader must skip the file with the same message, and recover must not touch it.
"""

from __future__ import annotations

import hashlib
import os
import uuid
from pathlib import Path

import numpy as np
import pytest

from recorder import cli
from recorder.errors import LayoutError, RecoverError
from recorder.h5reader import ProjectReader
from recorder.h5writer import ProjectWriter
from recorder.model import Header, Image, Transform
from recorder.recover import recover
from server.loader import load_directory


def recorded(tmp_path: Path) -> Path:
    path = tmp_path / f"{uuid.uuid4()}.h5"
    w = ProjectWriter(path, project_uuid=path.stem, name="dmg", frame_id="map")
    rng = np.random.default_rng(3)
    for i in range(6):
        stamp = 1_700_000_000 * 10**9 + i * 10**8
        w.write_transform(Transform(stamp, "map", "base", (i, 0, 0), (0, 0, 0, 1)))
        data = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
        header = Header(stamp, "cam")
        w.write_image(Image(str(uuid.uuid4()), header, 32, 32, "rgb8", False, 96, data))
    w.close()
    return path


def overwrite(path: Path, offset: int = 5000, size: int = 20_000) -> None:
    noise = np.random.default_rng(7).integers(0, 256, size, dtype=np.uint8).tobytes()
    with open(path, "r+b") as fh:
        fh.seek(offset)
        fh.write(noise)


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_reader_names_an_overwritten_root_as_damage(tmp_path: Path) -> None:
    path = recorded(tmp_path)
    overwrite(path)
    with pytest.raises(LayoutError, match=r"damaged HDF5 file.*sensorvault recover"):
        ProjectReader(path)


def test_recover_refuses_overwritten_metadata_and_leaves_the_file(tmp_path: Path) -> None:
    path = recorded(tmp_path)
    overwrite(path)
    before = sha(path)
    with pytest.raises(RecoverError, match="metadata is damaged"):
        recover(path)
    assert sha(path) == before


@pytest.mark.parametrize("command", ["info", "recover"])
def test_cli_prints_one_line_for_damaged_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str
) -> None:
    path = recorded(tmp_path)
    overwrite(path)
    assert cli.main([command, str(path)]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    assert err.startswith(f"sensorvault {command}: error: ") and "damaged" in err
    assert "Traceback" not in err


def test_loader_skips_a_damaged_file_with_the_damage_named(tmp_path: Path) -> None:
    good = recorded(tmp_path)
    bad = recorded(tmp_path)
    overwrite(bad)
    report = load_directory(tmp_path)
    assert [p.path.name for p in report.projects] == [good.name]
    (skipped,) = report.skipped
    assert skipped.path == bad
    assert "damaged HDF5 file" in skipped.reason and not skipped.reason.startswith("KeyError")


def test_cli_turns_an_unexpected_exception_into_one_line(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import recorder.commands.info as info

    def boom(args: object) -> int:
        raise RuntimeError("Unable to synchronously open object\nsecond line")

    monkeypatch.setattr(info, "run", boom)
    assert cli.main(["info", os.devnull]) == cli.INTERNAL_ERROR_EXIT == 70
    err = capsys.readouterr().err
    assert err == (
        "sensorvault info: internal error: RuntimeError: Unable to synchronously open object\n"
    )


def test_cli_still_reports_interrupts(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import recorder.commands.info as info

    def interrupted(args: object) -> int:
        raise KeyboardInterrupt

    monkeypatch.setattr(info, "run", interrupted)
    assert cli.main(["info", os.devnull]) == 130
    assert capsys.readouterr().err == "sensorvault info: interrupted\n"
