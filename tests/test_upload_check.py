"""The upload check reads each attribute once, and judges attributes by what it read.

``server.upload_check.check_upload`` runs ``ProjectReader.verify`` with the upload's checks
as its ``inspect``: the group is opened and its attributes read once for the size and type
checks and for the record. The bad-file kinds themselves are in
``tests/reliability/test_rel_bad_input.py``.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import h5py
import numpy as np
import pytest

from recorder import layout as L
from recorder.errors import LayoutError
from recorder.h5reader import ProjectReader, read_attributes
from server import upload_check
from server.upload_check import MAX_ATTRIBUTE_BYTES, check_upload
from tests.reliability.faults import write_project


def _count_reads(monkeypatch: pytest.MonkeyPatch) -> Counter[tuple[str, str]]:
    """(object name, attribute name) -> how often h5py read that attribute's value."""
    reads: Counter[tuple[str, str]] = Counter()
    real = h5py.AttributeManager.__getitem__

    def counting(self: h5py.AttributeManager, name: str) -> object:
        reads[(h5py.h5i.get_name(self._id).decode(), name)] += 1
        return real(self, name)

    monkeypatch.setattr(h5py.AttributeManager, "__getitem__", counting)
    return reads


def test_check_upload_reads_each_group_attribute_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = write_project(tmp_path, images=4, seed=5, width=640, height=480)  # SEEREP groups
    with ProjectReader(path) as r:
        groups = r.image_uuids()
    assert len(groups) == 4
    reads = _count_reads(monkeypatch)
    summary = check_upload(path)
    assert len(summary.images) == 4
    for uid in groups:
        where = f"/{L.GROUP_IMAGES}/{uid}"
        mine = {a: n for (obj, a), n in reads.items() if obj == where}
        assert L.ATTR_STAMP_SECONDS in mine and L.ATTR_ENCODING in mine
        assert set(mine.values()) == {1}, mine


def test_verify_without_inspect_still_reads_the_record(tmp_path: Path) -> None:
    path = write_project(tmp_path, images=2, seed=6, width=640, height=480)
    with h5py.File(path, "a") as f:
        victim = next(iter(f[L.GROUP_IMAGES].values()))
        del victim.attrs[L.ATTR_ENCODING]
        name = victim.name.rsplit("/", 1)[-1]
    with ProjectReader(path) as r:
        problem = r.verify(L.GROUP_IMAGES, name)
        assert problem is not None and f"missing required attribute {L.ATTR_ENCODING}" in problem
        others = [u for u in r.image_uuids() if u != name]
        assert [r.verify(L.GROUP_IMAGES, u) for u in others] == [None]
        # the held attributes are released: a later read goes to the file again
        assert r.read_image(others[0], with_data=False).encoding == "rgb8"


def test_a_large_attribute_is_measured_but_not_read(tmp_path: Path) -> None:
    path = tmp_path / "a.h5"
    with h5py.File(path, "w", libver="latest") as f:  # dense attribute storage: no 64 KiB cap
        f.attrs["big"] = np.zeros(MAX_ATTRIBUTE_BYTES // 8 + 1, dtype=np.float64)
        f.attrs["small"] = np.int32(3)
    with h5py.File(path, "r") as f:
        got = read_attributes(f, MAX_ATTRIBUTE_BYTES)
        unlimited = read_attributes(f)
    assert got["big"].value is None and got["big"].storage_size > MAX_ATTRIBUTE_BYTES
    assert got["small"].value == 3 and got["small"].storage_size == 4
    assert unlimited["big"].value.shape == (MAX_ATTRIBUTE_BYTES // 8 + 1,)
    problem = upload_check._attribute_problem("/", got)
    assert problem is not None and "'big'" in problem and f"limit {MAX_ATTRIBUTE_BYTES}" in problem


@pytest.mark.parametrize(
    ("value", "ok"),
    [
        (np.int64(5), True),
        (np.uint32(5), True),
        (np.array([5], dtype=np.int32), True),  # a 1-element array, as some writers store it
        (np.array([5, 6], dtype=np.int32), False),
        (np.float64(5.0), False),
        ("5", False),
        (np.bool_(True), False),
    ],
)
def test_stamps_must_be_one_integer(tmp_path: Path, value: object, ok: bool) -> None:
    path = tmp_path / "s.h5"
    with h5py.File(path, "w") as f:
        f.attrs[L.ATTR_STAMP_SECONDS] = value
    with h5py.File(path, "r") as f:
        problem = upload_check._attribute_problem("/g", read_attributes(f))
    if ok:
        assert problem is None
    else:
        assert problem is not None and "is not an integer" in problem


@pytest.mark.parametrize(
    ("value", "ok"),
    [
        ("cam", True),
        (np.bytes_(b"cam"), True),
        (np.array(["cam"], dtype=h5py.string_dtype()), True),  # a 1-element string array
        (np.float64(1.5), False),
        (np.arange(3), False),
        ("vlen int32", False),  # an object array of numbers, not of text
        ("reference", False),  # an object array of object references
    ],
)
def test_frame_id_must_be_text(tmp_path: Path, value: object, ok: bool) -> None:
    path = tmp_path / "f.h5"
    with h5py.File(path, "w") as f:
        if isinstance(value, str) and value == "vlen int32":
            vlen = h5py.vlen_dtype(np.int32)
            numbers = np.empty(1, dtype=vlen)
            numbers[0] = np.array([1, 2, 3], np.int32)
            f.attrs.create(L.ATTR_FRAME_ID, numbers, dtype=vlen)
        elif isinstance(value, str) and value == "reference":
            g = f.create_group("g")
            f.attrs.create(L.ATTR_FRAME_ID, [g.ref], dtype=h5py.ref_dtype)
        else:
            f.attrs[L.ATTR_FRAME_ID] = value
    with h5py.File(path, "r") as f:
        problem = upload_check._attribute_problem("/g", read_attributes(f))
    assert (problem is None) == ok, problem


def test_long_text_counts_by_its_characters(tmp_path: Path) -> None:
    path = write_project(tmp_path, images=1, seed=7)
    with h5py.File(path, "a") as f:
        f.attrs[L.ATTR_MISSION] = "m" * (MAX_ATTRIBUTE_BYTES + 1)  # a variable-length string
    with pytest.raises(LayoutError, match=f"'{L.ATTR_MISSION}' on / holds"):
        check_upload(path)
