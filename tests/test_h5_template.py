"""Image groups copied from cached templates (recorder.h5capi.GroupTemplates) are the groups
the writer makes attribute by attribute: same attributes, order, types, values."""

from __future__ import annotations

import re
import uuid as uuid_mod
from dataclasses import replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from h5py import h5, h5a

from recorder import h5capi, layout
from recorder import h5writer as W
from recorder.model import Header, Image
from tests.test_h5_fastpath import h5dump_text

KIB = 1024


def _stream() -> list[Image]:
    """Images whose constant attributes change mid-stream (frame, size, encoding, intrinsics,
    compressed format: a new template each) and come back (a cached template again)."""
    base = Image(
        uuid="",
        header=Header(0, "/cam_front", 0),
        height=2,
        width=100 * KIB,
        encoding="mono8",
        is_bigendian=False,
        step=100 * KIB,
        data=b"",
        camera_intrinsics_uuid=str(uuid_mod.UUID(int=99)),
    )
    variants = [
        {},
        {"header": Header(0, "cam é", 0)},
        {"height": 3, "encoding": "rgb8", "is_bigendian": True, "step": 300 * KIB},
        {"compressed_format": "png"},  # 11 attributes
        {"camera_intrinsics_uuid": ""},
        {},
        {"compressed_format": "png"},
    ]
    out = []
    for i in range(21):
        img = replace(base, **variants[(i // 3) % len(variants)])
        n = img.height * img.step if i % 4 else 70_000  # some sizes differ in a stream
        out.append(replace(
            img,
            uuid=str(uuid_mod.UUID(int=i + 1)),
            header=Header(1_700_000_000 * 10**9 + i * 1_000_003 + (i % 2) * 10**9,
                          img.header.frame_id, 2**32 - 2 + i),  # seq wraps
            data=bytes((i * 7 + j) % 251 for j in range(n)),
        ))  # fmt: skip
    return out


def _write(path: Path, images: list[Image], templates: bool,
           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(W, "_TEMPLATES", templates)
    path.parent.mkdir()
    with W.ProjectWriter(path, project_uuid=str(uuid_mod.UUID(int=7)), name="p",
                         frame_id="map", pack_below=0) as w:  # fmt: skip
        assert (w._templates is not None) == templates
        for img in images:
            w.write_image(img)
        kept = w._templates
        assert kept is None or 0 < len(kept) <= h5capi.TEMPLATES_MAX
    assert w._templates is None  # closed with the writer
    assert kept is None or kept._fid is None


def _native(obj: Any) -> list[tuple[str, str, Any]]:
    """(name, file type, value) of every attribute in the object header's order."""
    names: list[str] = []
    h5a.iterate(obj.id, lambda n: names.append(n.decode()), index_type=h5.INDEX_NAME,
                order=h5.ITER_NATIVE)  # fmt: skip
    out = []
    for name in names:
        aid = h5a.open(obj.id, name.encode())
        ftype = aid.get_type()
        desc = (ftype.get_class(), ftype.get_size(), ftype.dtype.str,
                ftype.is_variable_str() if ftype.get_class() == h5py.h5t.STRING else None,
                ftype.get_cset() if ftype.get_class() == h5py.h5t.STRING else None)
        out.append((name, repr(desc), obj.attrs[name]))
    return out


def _names(f: h5py.File) -> list[str]:
    out: list[str] = []
    f.visit(out.append)
    return out


def test_copied_image_groups_equal_directly_made_ones(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert W._FAST and W._TEMPLATES
    images = _stream()
    pid = str(uuid_mod.UUID(int=7))
    copied = tmp_path / "copied" / layout.file_name(pid)
    direct = tmp_path / "direct" / layout.file_name(pid)
    _write(copied, images, True, monkeypatch)
    _write(direct, images, False, monkeypatch)
    with h5py.File(copied, "r") as fc, h5py.File(direct, "r") as fd:
        assert _names(fc) == _names(fd)  # no template in the file
        for img in images:
            name = f"{layout.GROUP_IMAGES}/{img.uuid}"
            gc, gd = fc[name], fd[name]
            a, b = _native(gc), _native(gd)
            assert [x[:2] for x in a] == [x[:2] for x in b]
            for (_, _, va), (_, _, vb) in zip(a, b, strict=True):
                assert type(va) is type(vb) and np.array_equal(va, vb)
            attrs = dict((n, v) for n, _, v in a)
            assert len(attrs) == (11 if img.compressed_format else 10)
            sec, nsec = layout.ns_to_stamp(img.header.stamp_ns)
            assert (attrs[layout.ATTR_STAMP_SECONDS], attrs[layout.ATTR_STAMP_NANOS]) == (sec, nsec)
            assert attrs[layout.ATTR_HEADER_SEQ] == img.header.seq & 0xFFFFFFFF
            assert attrs[layout.ATTR_FRAME_ID] == layout.normalize_frame(img.header.frame_id)
            assert attrs[layout.ATTR_ENCODING] == img.encoding
            assert attrs[layout.ATTR_HEIGHT] == img.height
            assert bool(attrs[layout.ATTR_IS_BIGENDIAN]) == img.is_bigendian
            assert attrs.get(layout.ATTR_FORMAT, "") == img.compressed_format
            assert gc[layout.DATASET_RAWDATA][()].tobytes() == img.data
            meta = h5py.h5o.get_info(gc.id).addr  # raw bytes after the group's metadata
            assert gc[layout.DATASET_RAWDATA].id.get_offset() > meta
    # h5dump sees the same file but for the raw data's addresses (the copied object headers
    # are laid out in one piece)
    def unplaced(path: Path) -> str:
        return re.sub(r"OFFSET \d+", "OFFSET x", h5dump_text(path))

    assert unplaced(copied) == unplaced(direct)
    # nothing unreachable either: the copies' one-piece headers make the file no larger
    assert copied.stat().st_size <= direct.stat().st_size


def test_the_template_cache_is_bounded_and_copies_stay_right(tmp_path: Path) -> None:
    def attrs(k: int) -> list[h5capi.Attr]:
        return [(b"seconds", h5capi.I64, -k), (b"frame", h5capi.STR, f"f{k} é".encode()),
                (b"seq", h5capi.U32, k), (b"big", h5capi.BOOL, k % 2)]  # fmt: skip

    def open_ids() -> int:  # every open libhdf5 file and object of the process
        return int(h5py.h5f.get_obj_count(h5py.h5f.OBJ_ALL, h5py.h5f.OBJ_ALL))

    before = open_ids()
    templates = h5capi.GroupTemplates(W._GCPL.id, W._LIBVER, limit=2)
    made = []
    with h5py.File(tmp_path / "x.h5", "w") as f:
        group = f.create_group("g")
        for i, k in enumerate((0, 1, 2, 0, 3, 3, 1)):
            changed = [(b"seconds", h5capi.I64, 1000 + i), (b"seq", h5capi.U32, 2000 + i)]
            g = templates.group(group.id.id, b"%d" % i, k, lambda k=k: attrs(k), changed)
            h5capi.close_group(g)
            assert len(templates) <= 2
            made.append((k, i))
        for k, i in made:
            got = dict(f["g"][str(i)].attrs)
            assert got == {"seconds": 1000 + i, "frame": f"f{k} é", "seq": 2000 + i,
                           "big": bool(k % 2)}  # fmt: skip
        with pytest.raises(h5capi.H5CallError, match="'0'"):  # exists already
            templates.group(group.id.id, b"0", 0, lambda: attrs(0), [])
        with pytest.raises(h5capi.H5CallError, match="'nope'"):  # no such attribute
            templates.group(group.id.id, b"9", 9, lambda: attrs(9),
                            [(b"nope", h5capi.I64, 1)])  # fmt: skip
        assert "9" not in f["g"] and len(templates) <= 2
        g = templates.group(group.id.id, b"9", 9, lambda: attrs(9), [(b"seq", h5capi.U32, 5)])
        h5capi.close_group(g)
        assert dict(f["g"]["9"].attrs) == {"seconds": -9, "frame": "f9 é", "seq": 5,
                                           "big": True}  # fmt: skip
        assert list(f) == ["g"]
        # f and g; the template file and its root; the templates left (of keys 0 and 9)
        # keep their changing attributes open: none and one
        assert open_ids() == before + 2 + 2 + 1
    templates.close()
    templates.close()  # idempotent
    assert len(templates) == 0
    assert open_ids() == before
