"""Dictionary-coded summary tables (format 2): codec, files of format 1, inconsistent files."""

from __future__ import annotations

import uuid
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recorder import layout as L
from recorder.h5reader import ProjectReader
from recorder.h5summary import read_table, write_table
from recorder.summary_codec import Coded, decode, encode
from server.index import ProjectIndex
from server.query import LabelFilter, Query
from tests.server_data import write_scene


def labels_table(rows: list[tuple[object, ...]]) -> np.ndarray:
    return np.array(rows, dtype=L.SUMMARY_LABEL_DTYPE)


def test_encode_decode_round_trip() -> None:
    u = [str(uuid.UUID(int=i)).encode() for i in range(3)]
    table = labels_table([
        (u[0], 0, "det", "car", "", 0.5),
        (u[1], 1, "det", "Ünïcode ✓", "inst-1", 0.25),
        (u[2], 0, b"det", "car", "inst-1", 1.0),  # bytes are decoded
    ])
    index: dict[str, int] = {}
    disk = encode(table, index)
    assert disk.dtype == L.summary_disk_dtype(L.SUMMARY_LABEL_DTYPE)
    assert disk[L.COL_CATEGORY].tolist() == [0, 0, 0]  # one string, one code
    back, coded = decode(disk, list(index), L.SUMMARY_LABEL_DTYPE)
    assert back.dtype == L.SUMMARY_LABEL_DTYPE
    assert back[L.COL_LABEL].tolist() == ["car", "Ünïcode ✓", "car"]
    assert back[L.COL_CATEGORY].tolist() == ["det"] * 3
    assert back[L.COL_INSTANCE_UUID].tolist() == ["", "inst-1", "inst-1"]
    assert back[L.COL_CONFIDENCE].tolist() == [0.5, 0.25, 1.0]
    codes, names = coded[L.COL_LABEL].factorized()
    assert names == ["car", "Ünïcode ✓"] and codes.tolist() == [0, 1, 0]
    # appending reuses known strings and adds only new ones
    more = encode(labels_table([(u[0], 0, "seg", "car", "", 0.0)]), index)
    assert more[L.COL_LABEL].tolist() == [disk[L.COL_LABEL][0]]
    assert list(index)[-1] == "seg"


def test_decode_refuses_codes_past_the_string_table() -> None:
    disk = encode(labels_table([(b"x", 0, "a", "b", "", 0.0)]), {})
    with pytest.raises(ValueError, match="refers past"):
        decode(disk, ["a"], L.SUMMARY_LABEL_DTYPE)
    empty, coded = decode(disk[:0], [], L.SUMMARY_LABEL_DTYPE)
    assert empty.size == 0 and coded[L.COL_LABEL].factorized()[1] == []


def test_factorized_merges_duplicate_strings() -> None:
    c = Coded(np.array([2, 0, 1, 2]), ["b", "a", "b"])
    codes, names = c.factorized()
    assert names == ["a", "b"] and codes.tolist() == [1, 1, 0, 1]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.text(max_size=6), min_size=1, max_size=30), st.data())
def test_factorized_equals_a_sorted_unique_of_the_values(strings: list[str],
                                                         data: st.DataObject) -> None:
    codes = np.asarray(data.draw(st.lists(st.integers(0, len(strings) - 1), max_size=40)),
                       dtype=np.int64)
    got_codes, names = Coded(codes, strings).factorized()
    values = [strings[c] for c in codes.tolist()]
    assert names == sorted(set(values))  # code-point order, duplicates merged
    assert [names[c] for c in got_codes.tolist()] == values


def test_decode_without_strings_keeps_the_disk_rows() -> None:
    u = [str(uuid.UUID(int=i)).encode() for i in range(2)]
    table = labels_table([(u[0], 0, "det", "car", "", 0.5), (u[1], 1, "seg", "car", "i", 1.0)])
    index: dict[str, int] = {}
    disk = encode(table, index)
    rows, coded = decode(disk, list(index), L.SUMMARY_LABEL_DTYPE, with_strings=False)
    assert rows is disk  # no copy of a table already in the disk layout
    assert [list(index)[c] for c in coded[L.COL_CATEGORY].codes.tolist()] == ["det", "seg"]
    full, _ = decode(disk, list(index), L.SUMMARY_LABEL_DTYPE)
    assert full["label"].tolist() == ["car", "car"] and full is not disk


def _downgrade_to_format_1(path: Path) -> None:
    """Rewrite the summary as the recorder wrote it before format 2 (vlen string columns)."""
    with h5py.File(path, "r+") as f:
        grp = f[L.GROUP_SUMMARY]
        for name, dtype in ((L.SUMMARY_IMAGES, L.SUMMARY_IMAGE_DTYPE),
                            (L.SUMMARY_POINTCLOUDS, L.SUMMARY_POINTCLOUD_DTYPE),
                            (L.SUMMARY_INTRINSICS, L.SUMMARY_INTRINSICS_DTYPE),
                            (L.SUMMARY_LABELS, L.SUMMARY_LABEL_DTYPE)):
            got = read_table(grp, name, dtype)
            assert got is not None
            del grp[name], grp[L.summary_strings_name(name)]
            grp.create_dataset(name, data=got[0], maxshape=(None,), chunks=True)
            assert grp[name].dtype.fields[L.summary_string_columns(dtype)[0]][0].kind == "O"


def _records(index: ProjectIndex) -> list[tuple[object, ...]]:
    out = []
    for r in index.query(Query()):
        out.append((r.uuid, r.kind, r.stamp_ns, r.frame_id, r.intrinsics_uuid, r.has_tf,
                    sorted((lb.category, lb.name, lb.instance_uuid) for lb in r.labels),
                    None if r.aabb is None else r.aabb.tolist()))
    return out


def test_format_1_summary_and_coded_summary_index_alike(tmp_path: Path) -> None:
    scene = write_scene(tmp_path, "codec")
    path = next(tmp_path.glob("*.h5"))
    with ProjectReader(path) as r:
        coded = r.index_tables()
        scanned = r.scan_tables()
    assert coded.from_summary_tables and coded.coded  # format 2: codes came along
    assert f"{L.SUMMARY_LABELS}.{L.COL_LABEL}" in coded.coded
    _downgrade_to_format_1(path)
    with ProjectReader(path) as r:
        old = r.index_tables()
    assert old.from_summary_tables and not old.coded
    for a, b, c in zip((old.images, old.pointclouds, old.intrinsics, old.labels),
                       (coded.images, coded.pointclouds, coded.intrinsics, coded.labels),
                       scanned, strict=True):
        assert a.dtype == b.dtype == c.dtype
        key = sorted(map(str, a.tolist()))
        assert key == sorted(map(str, b.tolist())) == sorted(map(str, c.tolist()))
    ix_new = ProjectIndex.build(coded, "map")
    ix_old = ProjectIndex.build(old, "map")
    assert ix_new.n == len(scene.all_data) and _records(ix_new) == _records(ix_old)
    for lb in {(str(c), str(n)) for c, n in zip(old.labels[L.COL_CATEGORY],
                                                old.labels[L.COL_LABEL], strict=True)}:
        q = Query(labels=(LabelFilter(*lb),))
        assert ix_new.query_rows(q.validate()).tolist() == ix_old.query_rows(q.validate()).tolist()
    insts = sorted({str(i) for i in old.labels[L.COL_INSTANCE_UUID] if str(i)})
    assert insts
    for inst in insts:
        q = Query(instance_uuids=(inst,)).validate()
        assert ix_new.query_rows(q).tolist() == ix_old.query_rows(q).tolist()
        assert ix_new.query_rows(q).size > 0


def test_a_string_table_that_does_not_belong_to_its_table_is_not_trusted(
    tmp_path: Path,
) -> None:
    write_scene(tmp_path, "mismatch")
    path = next(tmp_path.glob("*.h5"))
    with h5py.File(path, "r+") as f:
        grp = f[L.GROUP_SUMMARY]
        table = grp[L.SUMMARY_LABELS][()]
        strings = grp[L.summary_strings_name(L.SUMMARY_LABELS)].asstr()[()].tolist()
        # another writer's string table (other id), e.g. left by an interrupted rewrite
        write_table(grp, "other", np.zeros(0, dtype=L.SUMMARY_LABEL_DTYPE))
        del grp[L.summary_strings_name(L.SUMMARY_LABELS)]
        grp.move(L.summary_strings_name("other"), L.summary_strings_name(L.SUMMARY_LABELS))
    with ProjectReader(path) as r:
        summary = r.index_tables()
        assert not summary.from_summary_tables  # scanned instead
        assert len(summary.labels) == len(table) and len(strings) > 0
