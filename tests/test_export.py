"""Sub-dataset export: tf sample planning (vs the server's own lookups), TransformService,
the h5 / MCAP / folder writers through a real grpc.aio server, naming and error handling."""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import grpc
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from server_data import INSTANCE, SEC, T0, Scene, write_scene
from test_png import decode_png

from recorder import cli
from recorder.errors import UsageError
from recorder.h5reader import ProjectReader
from recorder.model import Header, Image, Label, PointCloud, PointField, TransformSeries
from server import app
from server.api.v1 import transforms_pb2, transforms_pb2_grpc
from server.client import Client
from server.export import plan
from server.export.folder_export import FolderExport, cloud_array
from server.export.mcap_export import McapExport
from server.query import DataKind, LabelFilter, Polygon, Query, TimeInterval
from server.tf import TfTree
from server.vault import Vault


# ---------------------------------------------------------------- plan (pure)
@settings(max_examples=60, deadline=None)
@given(
    stamps=st.lists(st.integers(0, 1000), min_size=1, max_size=12, unique=True),
    at=st.lists(st.integers(-50, 1050), min_size=0, max_size=12),
)
def test_bracket_indices_are_the_interpolated_pairs(stamps: list[int], at: list[int]) -> None:
    st_arr = np.array(sorted(stamps), dtype=np.int64)
    got = set(plan.bracket_indices(st_arr, np.array(at, dtype=np.int64)).tolist())
    want: set[int] = set()
    n = len(st_arr)
    for s in at:
        if not st_arr[0] <= s <= st_arr[-1]:
            continue
        if n == 1:
            want.add(0)
            continue
        j = max(k for k in range(n) if st_arr[k] <= s)  # last sample at or before s
        j = min(j, n - 2)
        want |= {j, j + 1}
    assert got == want


def _tree(rng: np.random.Generator, n_dyn: int) -> tuple[TfTree, list[TransformSeries]]:
    def rot() -> np.ndarray:
        q = rng.normal(size=4)
        return q / np.linalg.norm(q)

    stamps = np.sort(rng.choice(np.arange(0, 10_000, 7), size=n_dyn, replace=False))
    series = [
        TransformSeries("map", "odom", True, np.array([5, 9]), rng.normal(size=(2, 3)),
                        np.stack([rot(), rot()])),
        TransformSeries("odom", "base", False, stamps.astype(np.int64),
                        rng.normal(size=(n_dyn, 3)), np.stack([rot() for _ in range(n_dyn)])),
        TransformSeries("base", "cam", True, np.array([0]), rng.normal(size=(1, 3)),
                        np.stack([rot()])),
        TransformSeries("odom", "unused", False, stamps[:1].astype(np.int64),
                        rng.normal(size=(1, 3)), np.stack([rot()])),
    ]
    return TfTree(series, "map"), series


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n_dyn=st.integers(1, 30), n_data=st.integers(1, 12))
def test_selected_samples_reproduce_every_lookup(seed: int, n_dyn: int, n_data: int) -> None:
    rng = np.random.default_rng(seed)
    tree, series = _tree(rng, n_dyn)
    dyn = series[1].stamps_ns
    # data at samples, between samples, at both ends and outside the range
    at = np.concatenate([rng.integers(int(dyn[0]) - 20, int(dyn[-1]) + 20, n_data),
                         dyn[:1], dyn[-1:], rng.choice(dyn, 2)])
    frames = [("cam", int(s)) for s in at[::2]] + [("base", int(s)) for s in at[1::2]]
    chosen = plan.place_data(tree, frames).result()
    assert {(s.parent, s.child) for s in chosen} == {("map", "odom"), ("odom", "base"),
                                                      ("base", "cam")}
    assert plan.tf_sample_count(chosen) < plan.tf_sample_count(series) or n_dyn <= 2 * len(at)
    sub = TfTree(chosen, "map")
    for frame, stamp in frames:
        m0, ok0 = tree.transforms_at(frame, np.array([stamp]))
        m1, ok1 = sub.transforms_at(frame, np.array([stamp]))
        assert ok0[0] == ok1[0], (frame, stamp)
        if ok0[0]:
            np.testing.assert_allclose(m1[0], m0[0], atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n_dyn=st.integers(1, 20),
       lo=st.integers(-100, 10_100), span=st.integers(0, 5000))
def test_window_samples_serve_every_stamp_in_the_window(
    seed: int, n_dyn: int, lo: int, span: int
) -> None:
    rng = np.random.default_rng(seed)
    tree, _ = _tree(rng, n_dyn)
    hi = lo + span
    sub = TfTree(plan.place_frames(tree, ["cam"], lo, hi).result(), "map")
    probe = np.linspace(lo, hi, 25).astype(np.int64)
    m0, ok0 = tree.transforms_at("cam", probe)
    m1, ok1 = sub.transforms_at("cam", probe)
    np.testing.assert_array_equal(ok0, ok1)
    np.testing.assert_allclose(m1[ok0], m0[ok0], atol=1e-12)


def test_merge_and_split_series_round_trip() -> None:
    rng = np.random.default_rng(1)
    tree, _ = _tree(rng, 25)
    pieces = list(plan.split_series(tree.edges(), max_samples=4))
    assert max(len(p.stamps_ns) for p in pieces) == 4
    merged = plan.merge_series(pieces)
    assert [(s.parent, s.child) for s in merged] == sorted((e.parent, e.child)
                                                           for e in tree.edges())
    for s in merged:
        (orig,) = [e for e in tree.edges() if (e.parent, e.child) == (s.parent, s.child)]
        np.testing.assert_array_equal(s.stamps_ns, orig.stamps_ns)
        np.testing.assert_array_equal(s.rotations, orig.rotations)


def test_format_and_target_names(tmp_path: Path) -> None:
    assert plan.resolve_format("a/b.h5", None) == "h5"
    assert plan.resolve_format("a/b.MCAP", None) == "mcap"
    assert plan.resolve_format("a/b/", None) == "folder"
    assert plan.resolve_format("a/b", "folder") == "folder"
    with pytest.raises(ValueError, match="cannot tell"):
        plan.resolve_format("a/b.bag", None)
    with pytest.raises(ValueError, match="unknown export format"):
        plan.resolve_format("a/b.h5", "zip")
    new = "7d3c3f3e-36a1-4c55-9a4e-3a47e8c1d2b0"
    named = "0e4c8c5b-8a0f-4f7e-b0a5-1c9d2e3f4a5b"
    assert plan.h5_target(f"{tmp_path}/", new) == (tmp_path / f"{new}.h5", new)
    assert plan.h5_target(str(tmp_path), new) == (tmp_path / f"{new}.h5", new)  # a folder
    assert plan.h5_target(f"{tmp_path}/{named}.h5", new) == (tmp_path / f"{named}.h5", named)
    assert plan.h5_target(f"{tmp_path}/sub.h5", new) == (tmp_path / "sub.h5", new)
    assert plan.compressed_extension("jpeg") == ".jpg"
    assert plan.compressed_extension("rgb8; png compressed bgr8") == ".png"
    assert plan.compressed_extension("qoi") == ".bin"
    assert plan.safe_topic_part("/camera-1/optical") == "camera_1/optical"
    assert plan.safe_topic_part("3d") == "_3d"


# ---------------------------------------------------------------- a real server
@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Scene, Scene]]:
    data = tmp_path_factory.mktemp("export_data")
    a, b = write_scene(data, "a"), write_scene(data, "b")
    holder: dict[str, object] = {}
    ready = threading.Event()

    async def main() -> None:
        stop = asyncio.Event()
        holder["stop"], holder["loop"] = stop, asyncio.get_running_loop()
        vault, _ = Vault.open(data)
        running = await app.start(vault, "127.0.0.1:0")
        holder["address"] = running.address
        ready.set()
        await stop.wait()
        await running.stop(0.5)

    thread = threading.Thread(target=lambda: asyncio.run(main()), daemon=True)
    thread.start()
    assert ready.wait(30)
    try:
        yield str(holder["address"]), a, b
    finally:
        loop = holder["loop"]
        assert isinstance(loop, asyncio.AbstractEventLoop)
        loop.call_soon_threadsafe(holder["stop"].set)  # type: ignore[attr-defined]
        thread.join(10)


def _edges(series: list[TransformSeries]) -> dict[tuple[str, str], list[int]]:
    return {(s.parent, s.child): [int(v) for v in s.stamps_ns] for s in series}


def test_transform_samples_rpc(served: tuple[str, Scene, Scene]) -> None:
    address, a, _ = served
    with Client(address) as c:
        two = _edges(c.transform_samples(a.project, data_uuids=a.images[1:3]))
        assert two == {("map", "odom"): [T0], ("odom", "base_link"): [T0, T0 + 10 * SEC],
                       ("base_link", "camera"): [T0]}
        cloud = _edges(c.transform_samples(a.project, data_uuids=a.clouds[:1]))
        assert ("base_link", "lidar") in cloud and ("base_link", "camera") not in cloud
        late = _edges(c.transform_samples(a.project, data_uuids=[a.missing_tf_image]))
        assert late == {("map", "odom"): [T0], ("base_link", "camera"): [T0]}  # no dynamic
        q = Query(projects=(a.project,), kind=DataKind.POINTCLOUD)
        assert _edges(c.transform_samples(a.project, query=q)) == cloud
        frames = _edges(c.transform_samples(a.project, frames=["lidar"],
                                            interval=(T0 + SEC, T0 + 2 * SEC)))
        assert frames == cloud
        outside = _edges(c.transform_samples(a.project, frames=["lidar"],
                                             interval=(T0 + 11 * SEC, T0 + 12 * SEC)))
        assert ("odom", "base_link") not in outside
        every = _edges(c.transform_samples(a.project, all_frames=True))
        assert set(every) == {("map", "odom"), ("odom", "base_link"), ("base_link", "camera"),
                              ("base_link", "lidar")}
        stub = transforms_pb2_grpc.TransformServiceStub(c._channel)
        bad = {
            "NOT_FOUND": transforms_pb2.TransformSamplesRequest(
                project="0e4c8c5b-8a0f-4f7e-b0a5-1c9d2e3f4a5b", all_frames=True),
            "INVALID_ARGUMENT": transforms_pb2.TransformSamplesRequest(project="../etc"),
        }
        for code, req in bad.items():
            with pytest.raises(grpc.RpcError) as err:
                list(stub.GetTransformSamples(req))
            assert err.value.code().name == code
        reversed_iv = transforms_pb2.TransformSamplesRequest(project=a.project, frames=["lidar"])
        reversed_iv.interval.from_ns, reversed_iv.interval.to_ns = T0 + 5, T0
        with pytest.raises(grpc.RpcError) as err:
            list(stub.GetTransformSamples(reversed_iv))
        assert err.value.code() is grpc.StatusCode.INVALID_ARGUMENT and "before" in str(
            err.value.details())
        unknown = transforms_pb2.TransformSamplesRequest(
            project=a.project, data_uuids=["0e4c8c5b-8a0f-4f7e-b0a5-1c9d2e3f4a5b"])
        with pytest.raises(grpc.RpcError) as err:
            list(stub.GetTransformSamples(unknown))
        assert err.value.code() is grpc.StatusCode.NOT_FOUND


QUERIES = {
    "all": Query(),
    "time": Query(intervals=(TimeInterval(T0 + 3 * SEC, T0 + 7 * SEC),)),
    "label": Query(labels=(LabelFilter("detections", "person"),)),
    "instance": Query(instance_uuids=(INSTANCE,)),
    "space": Query(polygon=Polygon(((3.0, -2.0), (9.0, -2.0), (9.0, 2.0), (3.0, 2.0)), -5, 10)),
    "clouds": Query(kind=DataKind.POINTCLOUD),
}


def test_h5_export_reloads_with_the_same_answers(
    served: tuple[str, Scene, Scene], tmp_path: Path
) -> None:
    address, a, _ = served
    sub = Query(projects=(a.project,), intervals=(TimeInterval(T0 + SEC, T0 + 20 * SEC),))
    with Client(address) as c:
        report = c.export(sub, f"{tmp_path}/", "h5")
        new = str(report["project_uuid"])
        path = Path(str(report["path"]))
        assert path == tmp_path / f"{new}.h5" and "serve_as" not in report
        exported = {r.uuid for r in c.query(sub)}
        assert report["results"] == len(exported) == 8  # images 1..4, the late one, 3 clouds
        with ProjectReader(path) as rd, ProjectReader(a.path) as src:
            assert set(rd.image_uuids()) | set(rd.pointcloud_uuids()) == exported
            assert rd.intrinsics_uuids() == [a.intrinsics]
            assert rd.info().frame_id == "map" and rd.info().closed_cleanly
            for uid in rd.image_uuids():
                x, y = rd.read_image(uid), src.read_image(uid)
                assert bytes(x.data) == bytes(y.data) and x.labels == y.labels
                assert x.header == y.header and x.camera_intrinsics_uuid == y.camera_intrinsics_uuid
            for uid in rd.pointcloud_uuids():
                x2, y2 = rd.read_pointcloud(uid), src.read_pointcloud(uid)
                assert bytes(x2.data) == bytes(y2.data) and x2.fields == y2.fields
                np.testing.assert_array_equal(x2.boundingbox, y2.boundingbox)
            k1, k2 = rd.read_intrinsics(a.intrinsics), src.read_intrinsics(a.intrinsics)
            np.testing.assert_array_equal(k1.k, k2.k)
            assert k1.max_viewing_distance == k2.max_viewing_distance
        vault, _ = Vault.open(tmp_path)
        for name, q in QUERIES.items():
            want = {r.uuid for r in c.query(replace(q, projects=(a.project,)))} & exported
            got = {r.uuid for r in vault.select(replace(q, projects=(new,)))}
            assert got == want, name
        assert vault.select(Query(uuids=(a.missing_tf_image,)))[0].has_tf is False


def test_h5_names(served: tuple[str, Scene, Scene], tmp_path: Path) -> None:
    address, a, _ = served
    q = Query(projects=(a.project,), uuids=(a.images[0],))
    with Client(address) as c:
        plain = c.export(q, str(tmp_path / "subset.h5"))
        assert plain["path"] == str(tmp_path / "subset.h5")
        assert plain["serve_as"] == f"{plain['project_uuid']}.h5"
        named = "0e4c8c5b-8a0f-4f7e-b0a5-1c9d2e3f4a5b"
        rep = c.export(q, str(tmp_path / f"{named}.h5"))
        assert rep["project_uuid"] == named and "serve_as" not in rep


def test_mcap_export_reads_back(served: tuple[str, Scene, Scene], tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    address, a, _ = served
    path = tmp_path / "x.mcap"
    with Client(address) as c:
        report = c.export(Query(projects=(a.project,)), str(path))
        lookup = c.lookup_transform(a.project, "map", "base_link", T0 + 5 * SEC)
    assert report["images"] == 6 and report["pointclouds"] == 3
    topics: dict[str, list[object]] = {}
    with AnyReader([path]) as reader:
        for conn, t, raw in reader.messages():
            topics.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    assert set(topics) == {"/camera/image_raw", "/camera/camera_info", "/lidar/points",
                           "/camera/labels/detections", "/lidar/labels/objects", "/tf",
                           "/tf_static"}
    assert len(topics["/camera/image_raw"]) == 6 and len(topics["/lidar/points"]) == 3
    (static,) = topics["/tf_static"]
    assert {(x.header.frame_id, x.child_frame_id) for x in static[1].transforms} == {  # type: ignore[attr-defined]
        ("map", "odom"), ("base_link", "camera"), ("base_link", "lidar")}
    dyn = [m for _, m in topics["/tf"]]
    assert [m.transforms[0].transform.translation.x for m in dyn] == [0.0, 10.0]  # type: ignore[attr-defined]
    assert lookup.translation.x == pytest.approx(5.0)
    dets = [m for _, m in topics["/camera/labels/detections"]]
    assert sorted(d.detections[0].results[0].hypothesis.class_id for d in dets) == [  # type: ignore[attr-defined]
        "car", "car", "person", "person", "person"]
    assert any(d.detections[0].id == INSTANCE for d in dets)  # type: ignore[attr-defined]
    with open(path, "rb") as fh:
        times = [m.log_time for _, _, m in make_reader(fh).iter_messages()]
    assert times == sorted(times)  # tf interleaved with the time-sorted data


def test_folder_export(served: tuple[str, Scene, Scene], tmp_path: Path) -> None:
    address, a, b = served
    out = tmp_path / "folder"
    with Client(address) as c:
        report = c.export(Query(labels=(LabelFilter("detections", "person"),)), f"{out}/")
        assert report["count"] == 6 and report["source_projects"] == sorted([a.project,
                                                                            b.project])
        doc = json.loads((out / "labels.json").read_text())
        assert [p["uuid"] for p in doc["projects"]] == sorted([a.project, b.project])
        for item in doc["items"]:
            pixels, depth, ctype = decode_png((out / item["file"]).read_bytes())
            assert (depth, ctype) == (8, 2)
            with ProjectReader(a.path if item["project"] == a.project else b.path) as rd:
                img = rd.read_image(item["uuid"])
            np.testing.assert_array_equal(pixels.reshape(-1), np.asarray(img.data))
            want = c.lookup_transform(item["project"], "map", "camera", item["stamp_ns"])
            np.testing.assert_allclose(np.array(item["pose"]["matrix"]).reshape(-1),
                                       list(want.matrix), atol=1e-12)
            assert item["labels"][0]["name"] == "person" and item["intrinsics"]["uuid"]
        late = c.export(Query(projects=(a.project,), uuids=(a.missing_tf_image, a.clouds[0])),
                        f"{tmp_path}/late/")
        items = json.loads((tmp_path / "late" / "labels.json").read_text())["items"]
        assert late["count"] == 2
        by_type = {i["type"]: i for i in items}
        assert by_type["image"]["pose"] is None  # no tf at its stamp: none guessed
        pts = np.load(tmp_path / "late" / by_type["pointcloud"]["file"])
        np.testing.assert_array_equal(
            pts, np.array([[-1, -1, -1], [1, 1, 1], [0.5, -0.5, 0]], dtype=np.float32))


def test_export_errors_change_nothing(
    served: tuple[str, Scene, Scene], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    address, a, _ = served
    with Client(address) as c:
        with pytest.raises(UsageError, match="2 projects"):
            c.export(Query(), str(tmp_path / "both.h5"))
        with pytest.raises(UsageError, match="2 projects"):
            c.export(Query(), str(tmp_path / "both.mcap"))
        assert not list(tmp_path.iterdir())
        keep = tmp_path / "keep.h5"
        keep.write_bytes(b"precious")
        with pytest.raises(UsageError, match="exists"):
            c.export(Query(projects=(a.project,)), str(keep))
        assert keep.read_bytes() == b"precious"
        (tmp_path / "full").mkdir()
        (tmp_path / "full" / "x").write_text("x")
        with pytest.raises(UsageError, match="not an empty folder"):
            c.export(Query(projects=(a.project,)), f"{tmp_path}/full/")
        with pytest.raises(UsageError, match="no project"):
            c.export(Query(projects=("0e4c8c5b-8a0f-4f7e-b0a5-1c9d2e3f4a5b",)), f"{tmp_path}/n/")

        import server.export.runner as runner

        real = runner.item_from_wire
        calls = {"n": 0}

        def failing(res: object) -> plan.ExportItem:
            calls["n"] += 1
            if calls["n"] == 3:
                raise OSError("disk on fire")
            return real(res)  # type: ignore[arg-type]

        monkeypatch.setattr(runner, "item_from_wire", failing)
        for out in (f"{tmp_path}/broken/", str(tmp_path / "broken.mcap"),
                    str(tmp_path / "broken.h5")):
            calls["n"] = 0
            with pytest.raises(OSError, match="on fire"):
                c.export(Query(projects=(a.project,)), out)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["full", "keep.h5"]


def test_query_cli_out(served: tuple[str, Scene, Scene], tmp_path: Path,
                       capsys: pytest.CaptureFixture[str]) -> None:
    address, a, _ = served
    out = tmp_path / "cli.mcap"
    code = cli.main(["query", "--server", address, "--project", a.project, "--type",
                     "pointcloud", "--out", str(out), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 0 and report["pointclouds"] == 3 and report["images"] == 0
    code = cli.main(["query", "--server", address, "--project", a.project, "--out",
                     str(tmp_path / "s.h5")])
    line = capsys.readouterr().out
    assert code == 0 and "wrote 9 results as h5" in line and "a server loads it as" in line
    code = cli.main(["query", "--server", address, "--format", "h5"])
    assert code != 0 and "--format needs --out" in capsys.readouterr().err


# ---------------------------------------------------------------- writers without a server
def _img(uid: str, encoding: str, data: bytes, h: int, w: int, step: int, *,
         fmt: str = "", big: bool = False) -> plan.ExportItem:
    return plan.ExportItem("p", Image(uid, Header(T0, "cam"), h, w, encoding, big, step,
                                      data, compressed_format=fmt,
                                      labels=[Label("c", "n", confidence=0.5)]))


def test_folder_writer_encodings(tmp_path: Path) -> None:
    depth = np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000
    floats = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    jpeg = b"\xff\xd8\xff\xe0fake-jpeg\xff\xd9"
    fields = [PointField("x", 0, 7, 1), PointField("y", 4, 7, 1), PointField("z", 8, 7, 1),
              PointField("intensity", 16, 7, 1)]
    pts = np.arange(2 * 3 * 6, dtype=np.float32).reshape(2, 3, 6)  # 24-byte points
    rows = np.zeros((2, 3 * 24 + 8), dtype=np.uint8)  # 8 bytes row padding
    rows[:, : 3 * 24] = pts.view(np.uint8).reshape(2, -1)
    cloud = PointCloud("c0", Header(T0, "lidar"), 2, 3, fields, False, 24, 3 * 24 + 8,
                       rows.tobytes(), True, np.zeros(6, np.float32))
    fx = FolderExport(tmp_path / "f")
    fx.begin([plan.ExportProject("p", "proj", "map")])
    fx.write(_img("d0", "16UC1", depth.astype(">u2").tobytes(), 3, 4, 8, big=True))
    fx.write(_img("j0", "bgr8", jpeg, 0, 0, 0, fmt="jpeg"))
    fx.write(_img("f0", "32FC1", floats.tobytes(), 3, 4, 16))
    fx.write(_img("y0", "yuv422", b"\x01\x02\x03\x04", 1, 2, 4))
    fx.write(plan.ExportItem("p", cloud))
    report = fx.close()
    assert report["count"] == 5 and report["images"] == 4 and report["pointclouds"] == 1
    root = tmp_path / "f"
    got, bits, ctype = decode_png((root / "images" / "d0.png").read_bytes())
    assert (bits, ctype) == (16, 0)
    np.testing.assert_array_equal(got[:, :, 0], depth)
    assert (root / "images" / "j0.jpg").read_bytes() == jpeg
    np.testing.assert_array_equal(np.load(root / "images" / "f0.npy"), floats)
    assert (root / "images" / "y0.raw").read_bytes() == b"\x01\x02\x03\x04"
    np.testing.assert_array_equal(np.load(root / "pointclouds" / "c0.npy"),
                                  pts.reshape(-1, 6)[:, [0, 1, 2, 4]])
    doc = json.loads((root / "labels.json").read_text())
    assert [i["file"] for i in doc["items"]] == [
        "images/d0.png", "images/j0.jpg", "images/f0.npy", "images/y0.raw", "pointclouds/c0.npy"]
    assert doc["items"][0]["labels"] == [{"category": "c", "name": "n", "confidence": 0.5}]
    assert all(i["pose"] is None for i in doc["items"])  # no tf given
    np.testing.assert_array_equal(cloud_array(cloud)[:, 3], pts.reshape(-1, 6)[:, 4])


def test_mcap_writer_compressed_and_mono16(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    path = tmp_path / "c.mcap"
    mx = McapExport(path)
    mx.begin([plan.ExportProject("p", "proj", "map")])
    mx.write(_img("j0", "bgr8", b"\xff\xd8jpeg\xff\xd9", 0, 0, 0, fmt="jpeg"))
    mx.write(_img("d0", "mono16", np.arange(6, dtype="<u2").tobytes(), 2, 3, 6))
    mx.close()
    seen = {}
    with AnyReader([path]) as reader:
        for conn, _, raw in reader.messages():
            seen[conn.topic] = reader.deserialize(raw, conn.msgtype)
    assert seen["/cam/image_raw/compressed"].format == "jpeg"  # type: ignore[attr-defined]
    assert bytes(seen["/cam/image_raw/compressed"].data) == b"\xff\xd8jpeg\xff\xd9"  # type: ignore[attr-defined]
    assert seen["/cam/image_raw"].encoding == "mono16"  # type: ignore[attr-defined]
    assert "/tf" not in seen and not path.with_name("c.mcap.part").exists()
