"""Tests of raymvs_cli.io: round trips of every format, real-format fixtures, malformed files."""

from __future__ import annotations

import logging
import os
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from raymvs_cli.core.errors import RaymvsError
from raymvs_cli.core.types import View
from raymvs_cli.io import dtu
from raymvs_cli.io.atomic import atomic_save_torch, atomic_write, atomic_write_bytes
from raymvs_cli.io.images import (
    apply_exif_orientation,
    image_size,
    list_images,
    read_image,
    write_image,
)
from raymvs_cli.io.mvsnet import MVSNetCam, read_cam, read_pair, write_cam, write_pair
from raymvs_cli.io.pfm import read_pfm, write_pfm
from raymvs_cli.io.ply import read_ply, write_ply
from raymvs_cli.io.scene import load_mvsnet_scene, write_mvsnet_scene

# The first camera of MVSNet's DTU training set, as the file looks (1/4 resolution intrinsics).
DTU_CAM_0 = """extrinsic
0.970263 0.00747983 0.241939 -191.02
-0.0147429 0.999493 0.0282234 3.28832
-0.241605 -0.030951 0.969881 22.5401
0.0 0.0 0.0 1.0

intrinsic
361.54125 0.0 82.900625
0.0 360.3975 66.383875
0.0 0.0 1.0

425.0 2.5
"""

DTU_PAIR_SNIPPET = """3
0
10 10 2346.41 1 2036.53 9 1243.89 12 1052.87 11 1000.84 13 703.583 2 604.456 8 439.759 14 327.419 27 249.278
1
10 9 2850.87 10 2583.94 2 2105.59 0 2052.84 8 1868.24 13 1184.23 14 1017.51 12 961.966 7 670.208 15 657.218
2
3 3 100.5 1 50.25 0 1e-3
"""  # noqa: E501


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.array([rx, ry, rz], dtype=np.float64))
    return R


def _cam_from_world(rx=0.1, ry=-0.2, rz=0.3, t=(0.5, -1.0, 3.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rotation(rx, ry, rz)
    T[:3, 3] = t
    return T


def _dirty(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# ---- atomic ---------------------------------------------------------------------------------
def test_atomic_write_replaces_and_keeps_suffix(tmp_path):
    target = tmp_path / "sub" / "out.png"
    with atomic_write(target) as tmp:
        assert tmp.parent == target.parent and tmp.suffix == ".png"
        assert tmp.name.startswith(".out.png.tmp-")
        tmp.write_bytes(b"new")
    assert target.read_bytes() == b"new"
    assert _dirty(target.parent) == ["out.png"]
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600


def test_atomic_write_exception_leaves_nothing(tmp_path):
    target = tmp_path / "x.txt"
    with pytest.raises(RuntimeError):
        with atomic_write(target) as tmp:
            tmp.write_text("partial")
            raise RuntimeError("boom")
    assert _dirty(tmp_path) == []
    # An existing file survives a failed rewrite unchanged.
    atomic_write_bytes(target, b"old")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as tmp:
            tmp.write_text("partial")
            raise RuntimeError("boom")
    assert target.read_bytes() == b"old"
    assert _dirty(tmp_path) == ["x.txt"]


def test_atomic_save_torch(tmp_path):
    import torch

    atomic_save_torch(tmp_path / "a.pt", {"w": torch.arange(3)})
    assert torch.load(tmp_path / "a.pt", weights_only=True)["w"].tolist() == [0, 1, 2]
    assert _dirty(tmp_path) == ["a.pt"]


# ---- pfm ------------------------------------------------------------------------------------
@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("shape", [(4, 5), (3, 2, 3)])
def test_pfm_round_trip(tmp_path, little_endian, shape):
    a = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    write_pfm(tmp_path / "a.pfm", a, little_endian=little_endian)
    b = read_pfm(tmp_path / "a.pfm")
    assert b.dtype == np.float32 and b.shape == shape
    np.testing.assert_array_equal(a, b)


def test_pfm_rows_bottom_up_and_header_variants(tmp_path):
    # 2 rows x 3 columns; the file stores the bottom row first.
    top, bottom = [1.0, 2.0, 3.0], [4.0, 5.0, 6.0]
    body = struct.pack("<6f", *(bottom + top))
    for header in (b"Pf\n3 2\n-1.0\n", b"Pf\n3\n2\n-1\n", b"Pf\r\n3 2\r\n-1.000000\r\n"):
        (tmp_path / "h.pfm").write_bytes(header + body)
        np.testing.assert_array_equal(read_pfm(tmp_path / "h.pfm"), [top, bottom])
    # Big endian, positive scale.
    (tmp_path / "b.pfm").write_bytes(b"Pf\n3 2\n1.0\n" + struct.pack(">6f", *(bottom + top)))
    np.testing.assert_array_equal(read_pfm(tmp_path / "b.pfm"), [top, bottom])


def test_pfm_malformed(tmp_path):
    write_pfm(tmp_path / "ok.pfm", np.ones((8, 8), np.float32))
    data = (tmp_path / "ok.pfm").read_bytes()
    (tmp_path / "trunc.pfm").write_bytes(data[:-10])
    with pytest.raises(RaymvsError, match=r"trunc\.pfm.*truncated"):
        read_pfm(tmp_path / "trunc.pfm")
    (tmp_path / "magic.pfm").write_bytes(b"P6\n8 8\n255\n" + bytes(192))
    with pytest.raises(RaymvsError, match=r"magic\.pfm.*not a PFM"):
        read_pfm(tmp_path / "magic.pfm")
    (tmp_path / "size.pfm").write_bytes(b"Pf\n8 x\n-1\n" + bytes(256))
    with pytest.raises(RaymvsError, match=r"size\.pfm"):
        read_pfm(tmp_path / "size.pfm")
    with pytest.raises(RaymvsError, match=r"missing\.pfm"):
        read_pfm(tmp_path / "missing.pfm")


# ---- mvsnet cams and pairs ------------------------------------------------------------------
def test_read_real_dtu_cam(tmp_path):
    path = tmp_path / "00000000_cam.txt"
    path.write_text(DTU_CAM_0)
    cam = read_cam(path)
    assert cam.cam_from_world[0, 3] == -191.02 and cam.cam_from_world[2, 1] == -0.030951
    assert cam.K[0, 0] == 361.54125 and cam.K[1, 2] == 66.383875
    assert (cam.depth_min, cam.depth_interval) == (425.0, 2.5)
    assert cam.depth_num is None and cam.depth_max is None
    dmin, dmax = cam.depth_range(192, 1.06)
    assert dmin == 425.0 and dmax == pytest.approx(425.0 + 2.5 * 1.06 * 191)
    # Same file with Windows line endings and trailing spaces parses identically.
    (tmp_path / "crlf.txt").write_bytes(DTU_CAM_0.replace("\n", "  \r\n").encode())
    crlf = read_cam(tmp_path / "crlf.txt")
    np.testing.assert_array_equal(crlf.K, cam.K)
    np.testing.assert_array_equal(crlf.cam_from_world, cam.cam_from_world)


@pytest.mark.parametrize(
    "depth_num, depth_max", [(None, None), (128, None), (192, 7.25)], ids=["2", "3", "4"]
)
def test_cam_round_trip(tmp_path, depth_num, depth_max):
    K = np.array([[1000.1, 0.0, 319.7], [0.0, 1001.3, 255.2], [0.0, 0.0, 1.0]])
    cam = MVSNetCam(_cam_from_world(), K, 0.5, 0.0123456789, depth_num, depth_max)
    write_cam(tmp_path / "c.txt", cam)
    lines = (tmp_path / "c.txt").read_text().splitlines()
    assert lines[0] == "extrinsic" and lines[6] == "intrinsic" and lines[5] == lines[10] == ""
    assert len(lines[11].split()) == 2 + (depth_num is not None) + (depth_max is not None)
    back = read_cam(tmp_path / "c.txt")
    np.testing.assert_array_equal(back.cam_from_world, cam.cam_from_world)
    np.testing.assert_array_equal(back.K, cam.K)
    assert (back.depth_min, back.depth_interval) == (cam.depth_min, cam.depth_interval)
    assert (back.depth_num, back.depth_max) == (depth_num, depth_max)
    dmin, dmax = back.depth_range(default_num=100, interval_scale=2.0)
    expected = depth_max if depth_max else 0.5 + 0.0123456789 * 2.0 * ((depth_num or 100) - 1)
    assert dmin == 0.5 and dmax == pytest.approx(expected)


def _bad_cam(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(RaymvsError) as info:
        read_cam(path)
    assert name in str(info.value)
    return str(info.value)


def test_cam_malformed(tmp_path):
    lines = DTU_CAM_0.splitlines()
    three_rows = "\n".join(lines[:3] + lines[4:])  # extrinsic with 3 rows
    assert "3 rows" in _bad_cam(tmp_path, "rows.txt", three_rows)
    two_k_rows = "\n".join(lines[:9] + lines[10:])
    assert "intrinsic row 3" in _bad_cam(tmp_path, "krows.txt", two_k_rows)
    assert "line 3" in _bad_cam(tmp_path, "nan.txt", DTU_CAM_0.replace("3.28832", "abc"))
    msg = _bad_cam(tmp_path, "neg.txt", DTU_CAM_0.replace("425.0 2.5", "-425.0 2.5"))
    assert "depth_min" in msg and "line 12" in msg  # 1-based (MVSNet code says lines[11])
    assert "depth_interval" in _bad_cam(tmp_path, "int.txt", DTU_CAM_0.replace("2.5\n", "0\n"))
    assert "orthonormal" in _bad_cam(
        tmp_path, "rot.txt", DTU_CAM_0.replace("0.970263 0.00747983", "1.5 0.00747983")
    )
    assert "depth line" in _bad_cam(tmp_path, "nodepth.txt", "\n".join(lines[:10]))
    assert "extrinsic" in _bad_cam(tmp_path, "empty.txt", "")
    assert "depth_max" in _bad_cam(
        tmp_path, "dmax.txt", DTU_CAM_0.replace("425.0 2.5", "425.0 2.5 192 400")
    )


def test_read_pair_fixture(tmp_path):
    path = tmp_path / "pair.txt"
    path.write_text(DTU_PAIR_SNIPPET)
    pairs = read_pair(path)
    assert list(pairs) == [0, 1, 2]
    assert len(pairs[0]) == 10 and pairs[0][0] == (10, 2346.41) and pairs[0][-1] == (27, 249.278)
    assert pairs[1][3] == (0, 2052.84)
    assert pairs[2] == [(3, 100.5), (1, 50.25), (0, 1e-3)]


def test_pair_round_trip(tmp_path):
    pairs = {0: [(1, 0.5), (2, 1 / 3)], 1: [(0, 12.0)], 2: []}
    write_pair(tmp_path / "pair.txt", pairs)
    assert read_pair(tmp_path / "pair.txt") == pairs


def test_pair_malformed(tmp_path):
    cases = {
        "nonnum.txt": ("2\n0\n1 1 abc\n1\n1 0 1.0\n", "line 3"),
        "count.txt": ("1\n0\n2 1 1.0\n", "source count 2"),
        "short.txt": ("3\n0\n1 1 1.0\n1\n1 0 1.0\n", "announces 3"),
        "id.txt": ("1\nzero\n0\n", "line 2"),
    }
    for name, (text, fragment) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(RaymvsError) as info:
            read_pair(tmp_path / name)
        assert name in str(info.value) and fragment in str(info.value)


# ---- images ---------------------------------------------------------------------------------
def _blocks() -> np.ndarray:
    """32x48 RGB with distinct flat quadrant colours (survives JPEG)."""
    a = np.zeros((32, 48, 3), np.uint8)
    a[:16, :24] = (250, 10, 10)
    a[:16, 24:] = (10, 250, 10)
    a[16:, :24] = (10, 10, 250)
    a[16:, 24:] = (250, 250, 10)
    return a


def _quadrants(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    return img[[h // 4, h // 4, 3 * h // 4, 3 * h // 4], [w // 4, 3 * w // 4, w // 4, 3 * w // 4]]


def _jpeg_with_orientation(path: Path, rgb: np.ndarray, orientation: int) -> None:
    """A JPEG whose APP1 segment holds a minimal EXIF block with the orientation tag."""
    ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 98])
    assert ok
    jpeg = buf.tobytes()
    tiff = b"MM\x00\x2a\x00\x00\x00\x08" + struct.pack(">H", 1)
    tiff += struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack(">I", 0)
    exif = b"Exif\x00\x00" + tiff
    app1 = b"\xff\xe1" + struct.pack(">H", len(exif) + 2) + exif
    path.write_bytes(jpeg[:2] + app1 + jpeg[2:])


@pytest.mark.parametrize("orientation", [1, 3, 6, 8])
def test_read_image_exif_orientation(tmp_path, orientation):
    stored = _blocks()
    path = tmp_path / f"o{orientation}.jpg"
    _jpeg_with_orientation(path, stored, orientation)
    img = read_image(path)
    upright = apply_exif_orientation(stored, orientation)
    assert img.shape == upright.shape and img.dtype == np.uint8
    assert np.abs(_quadrants(img).astype(int) - _quadrants(upright)).max() < 12
    assert image_size(path) == (upright.shape[1], upright.shape[0])
    # OpenCV's own EXIF handling agrees on this file.
    assert cv2.imread(str(path), cv2.IMREAD_COLOR).shape == upright.shape


def test_exif_orientation_matches_pillow():
    pil = pytest.importorskip("PIL.Image")
    from PIL import ImageOps

    stored = np.random.default_rng(1).integers(0, 256, (5, 7, 3)).astype(np.uint8)
    for orientation in range(1, 9):
        img = pil.fromarray(stored)
        exif = pil.Exif()
        exif[0x0112] = orientation
        img.info["exif"] = exif.tobytes()
        img.getexif()[0x0112] = orientation
        ref = np.asarray(ImageOps.exif_transpose(img))
        np.testing.assert_array_equal(apply_exif_orientation(stored, orientation), ref)


def test_read_image_conversions(tmp_path):
    gray = np.arange(12 * 10, dtype=np.uint8).reshape(12, 10)
    cv2.imwrite(str(tmp_path / "g.png"), gray)
    img = read_image(tmp_path / "g.png")
    assert img.shape == (12, 10, 3) and np.array_equal(img[:, :, 1], gray)
    g16 = (np.arange(12 * 10, dtype=np.uint16).reshape(12, 10) * 500).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "g16.png"), g16)
    img = read_image(tmp_path / "g16.png")
    assert img.dtype == np.uint8 and np.array_equal(img[:, :, 0], (g16 >> 8).astype(np.uint8))
    rgba = np.dstack([_blocks(), np.full((32, 48), 9, np.uint8)])
    cv2.imwrite(str(tmp_path / "a.png"), rgba[:, :, [2, 1, 0, 3]])
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), _blocks())


def test_write_image_round_trip_and_errors(tmp_path):
    rgb = np.random.default_rng(2).integers(0, 256, (9, 11, 3)).astype(np.uint8)
    write_image(tmp_path / "x.png", rgb)
    np.testing.assert_array_equal(read_image(tmp_path / "x.png"), rgb)
    assert image_size(tmp_path / "x.png") == (11, 9)
    # RGB order on disk is standard: OpenCV reads it back as BGR.
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "x.png"))[:, :, ::-1], rgb)
    write_image(tmp_path / "x.jpg", _blocks())
    assert (
        np.abs(_quadrants(read_image(tmp_path / "x.jpg")).astype(int) - _quadrants(_blocks())).max()
        < 12
    )
    (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not a jpeg")
    with pytest.raises(RaymvsError, match=r"bad\.jpg"):
        read_image(tmp_path / "bad.jpg")
    data = (tmp_path / "x.jpg").read_bytes()
    (tmp_path / "half.jpg").write_bytes(data[: len(data) // 3])
    with pytest.raises(RaymvsError, match=r"half\.jpg"):
        read_image(tmp_path / "half.jpg")
    with pytest.raises(RaymvsError, match=r"nope\.png"):
        read_image(tmp_path / "nope.png")


def test_list_images(tmp_path):
    for name in ["b.JPG", "a.png", "c.TIFF", ".hidden.jpg", "notes.txt", "d.webp", "e.jpeg"]:
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "dir.png").mkdir()
    names = [p.name for p in list_images(tmp_path)]
    assert names == ["a.png", "b.JPG", "c.TIFF", "d.webp", "e.jpeg"]
    with pytest.raises(RaymvsError, match="missing"):
        list_images(tmp_path / "missing")


# ---- ply ------------------------------------------------------------------------------------
@pytest.mark.parametrize("with_rgb", [False, True])
@pytest.mark.parametrize("with_normals", [False, True])
def test_ply_round_trip(tmp_path, with_rgb, with_normals):
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (50, 3)).astype(np.uint8) if with_rgb else None
    normals = rng.normal(size=(50, 3)).astype(np.float32) if with_normals else None
    write_ply(tmp_path / "p.ply", xyz, rgb, normals)
    data = (tmp_path / "p.ply").read_bytes()
    assert data.startswith(b"ply\nformat binary_little_endian 1.0\n")
    out = read_ply(tmp_path / "p.ply")
    np.testing.assert_array_equal(out["xyz"], xyz)
    assert ("rgb" in out) == with_rgb and ("normals" in out) == with_normals
    if with_rgb:
        np.testing.assert_array_equal(out["rgb"], rgb)
    if with_normals:
        np.testing.assert_array_equal(out["normals"], normals)


def test_ply_written_in_chunks_equals_one_write(tmp_path):
    from raymvs_cli.io.ply import write_ply_chunks

    rng = np.random.default_rng(0)
    parts = [
        (rng.normal(size=(n, 3)), rng.integers(0, 256, (n, 3), dtype=np.uint8), rng.random((n, 3)))
        for n in (5, 0, 7)
    ]
    assert write_ply_chunks(tmp_path / "chunks.ply", parts) == 12
    write_ply(tmp_path / "one.ply", *(np.concatenate([p[i] for p in parts]) for i in range(3)))
    assert (tmp_path / "chunks.ply").read_bytes() == (tmp_path / "one.ply").read_bytes()
    with pytest.raises(ValueError, match="same attributes"):
        write_ply_chunks(tmp_path / "bad.ply", [parts[0], (parts[2][0], None, None)])
    assert not (tmp_path / "bad.ply").exists()


def test_ply_empty(tmp_path):
    write_ply(tmp_path / "e.ply", np.zeros((0, 3)))
    assert read_ply(tmp_path / "e.ply")["xyz"].shape == (0, 3)


def test_read_ascii_ply_with_faces(tmp_path):
    text = """ply
format ascii 1.0
comment hand written
element vertex 3
property float x
property float y
property float z
property uchar red
property uchar green
property uchar blue
property uchar alpha
element face 1
property list uchar int vertex_indices
end_header
0 0 0 255 0 0 255
1.5 0 0 0 255 0 255
0 2 -3.25 0 0 255 128
3 0 1 2
"""
    (tmp_path / "a.ply").write_text(text)
    out = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(out["xyz"], [[0, 0, 0], [1.5, 0, 0], [0, 2, -3.25]])
    np.testing.assert_array_equal(out["rgb"], [[255, 0, 0], [0, 255, 0], [0, 0, 255]])
    assert "normals" not in out


def test_read_big_endian_ply_faces_first_and_extra_props(tmp_path):
    # Faces before vertices (unusual but legal), doubles, an extra 'quality' property.
    header = (
        b"ply\nformat binary_big_endian 1.0\nobj_info from a test\n"
        b"element face 2\nproperty list uchar int vertex_indices\n"
        b"element vertex 3\nproperty double x\nproperty double y\nproperty double z\n"
        b"property float quality\nproperty float nx\nproperty float ny\nproperty float nz\n"
        b"end_header\n"
    )
    faces = struct.pack(">B3i", 3, 0, 1, 2) + struct.pack(">B4i", 4, 0, 1, 2, 0)
    verts = b"".join(
        struct.pack(">3d4f", *p, 0.5, 0.0, 0.0, 1.0) for p in [(1, 2, 3), (4, 5, 6), (7, 8, 9)]
    )
    (tmp_path / "b.ply").write_bytes(header + faces + verts)
    out = read_ply(tmp_path / "b.ply")
    np.testing.assert_array_equal(out["xyz"], [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    np.testing.assert_array_equal(out["normals"], [[0, 0, 1]] * 3)


def test_ply_malformed(tmp_path):
    write_ply(tmp_path / "ok.ply", np.ones((10, 3)))
    data = (tmp_path / "ok.ply").read_bytes()
    (tmp_path / "trunc.ply").write_bytes(data[:-7])
    with pytest.raises(RaymvsError, match=r"trunc\.ply.*truncated"):
        read_ply(tmp_path / "trunc.ply")
    (tmp_path / "nohdr.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\n")
    with pytest.raises(RaymvsError, match=r"nohdr\.ply.*end_header"):
        read_ply(tmp_path / "nohdr.ply")
    (tmp_path / "txt.ply").write_text("hello")
    with pytest.raises(RaymvsError, match=r"txt\.ply"):
        read_ply(tmp_path / "txt.ply")


# ---- mvsnet scene ---------------------------------------------------------------------------
def _views(n: int, width: int = 40, height: int = 30) -> list[View]:
    K = np.array([[50.0, 0.0, (width - 1) / 2], [0.0, 52.0, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return [
        View(
            name=f"{i:08d}",
            image_path=None,
            K=K,
            cam_from_world=_cam_from_world(0.1 * i, 0.05, -0.02 * i, (i, 0.5, 2.0)),
            width=width,
            height=height,
            depth_min=1.0 + 0.1 * i,
            depth_max=5.0 + 0.3 * i,
        )
        for i in range(n)
    ]


def test_mvsnet_scene_round_trip(tmp_path):
    views = _views(3)
    rng = np.random.default_rng(4)
    images = [rng.integers(0, 256, (30, 40, 3)).astype(np.uint8) for _ in views]
    depths = [rng.uniform(1, 5, (30, 40)).astype(np.float32) for _ in views]
    depths[1][:5] = 0.0
    pairs = {0: [(1, 2.0), (2, 1.0)], 1: [(0, 2.0)], 2: [(1, 0.5), (0, 0.25)]}
    write_mvsnet_scene(tmp_path / "s", views, images, pairs, depths=depths, depth_num=64)
    scene = load_mvsnet_scene(tmp_path / "s")
    assert [v.name for v in scene.views] == ["00000000", "00000001", "00000002"]
    assert scene.pairs == pairs
    for i, (a, b) in enumerate(zip(views, scene.views, strict=True)):
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.cam_from_world, b.cam_from_world)
        assert (b.width, b.height) == (40, 30)
        assert (b.depth_min, b.depth_max) == (a.depth_min, a.depth_max)
        np.testing.assert_array_equal(read_image(b.image_path), images[i])
        np.testing.assert_array_equal(read_pfm(scene.gt_depth_paths[i]), depths[i])
    cam = read_cam(tmp_path / "s" / "cams" / "00000002_cam.txt")
    assert cam.depth_num == 64
    assert cam.depth_interval == pytest.approx((views[2].depth_max - views[2].depth_min) / 63)
    assert not list((tmp_path / "s").rglob(".*tmp*"))


def test_mvsnet_scene_names_and_errors(tmp_path, caplog):
    root = tmp_path / "s"
    views = _views(2)
    images = [np.zeros((30, 40, 3), np.uint8)] * 2
    write_mvsnet_scene(root, views, images, {0: [(1, 1.0)], 1: [(0, 1.0)]}, image_format="jpg")
    # Short image names ("000.png") still match cams by integer id; a stray file is skipped.
    (root / "images" / "00000001.jpg").rename(root / "images" / "001.jpg")
    (root / "images" / "preview.jpg").write_bytes((root / "images" / "001.jpg").read_bytes())
    scene = load_mvsnet_scene(root)
    assert [v.name for v in scene.views] == ["00000000", "001"]
    # Intrinsics for a 4x larger image than stored: loaded as written, with a warning.
    cam = read_cam(root / "cams" / "00000000_cam.txt")
    K = cam.K.copy()
    K[:2] *= 4
    write_cam(root / "cams" / "00000000_cam.txt", MVSNetCam(cam.cam_from_world, K, 1.0, 0.01))
    with caplog.at_level(logging.WARNING):
        scene = load_mvsnet_scene(root, interval_scale=2.0)
    assert "principal point" in caplog.text
    np.testing.assert_array_equal(scene.views[0].K, K)
    assert scene.views[0].depth_max == pytest.approx(1.0 + 0.01 * 2.0 * 191)
    (root / "cams" / "00000000_cam.txt").write_text("extrinsic\n1 0 0\n")
    with pytest.raises(RaymvsError, match="00000000_cam.txt"):
        load_mvsnet_scene(root)
    (root / "pair.txt").unlink()
    with pytest.raises(RaymvsError, match="pair.txt"):
        load_mvsnet_scene(root)


# ---- dtu ------------------------------------------------------------------------------------
def test_dtu_constants():
    assert len(dtu.DTU_TRAIN_SCANS) == 79 and len(dtu.DTU_VAL_SCANS) == 18
    assert len(dtu.DTU_TEST_SCANS) == 22
    all_scans = dtu.DTU_TRAIN_SCANS + dtu.DTU_VAL_SCANS + dtu.DTU_TEST_SCANS
    assert len(set(all_scans)) == len(all_scans) == 119


def test_dtu_real_cam_scaled_x4(tmp_path):
    (tmp_path / "Cameras" / "train").mkdir(parents=True)
    (tmp_path / "Cameras" / "train" / "00000000_cam.txt").write_text(DTU_CAM_0)
    (tmp_path / "Cameras" / "pair.txt").write_text(DTU_PAIR_SNIPPET)
    cam = dtu.read_dtu_cam(tmp_path, 0)
    np.testing.assert_allclose(cam.K, [[1446.165, 0, 331.6025], [0, 1441.59, 265.5355], [0, 0, 1]])
    assert cam.depth_range(dtu.DTU_DEPTH_NUM, dtu.DTU_INTERVAL_SCALE)[1] == pytest.approx(931.15)
    assert dtu.read_dtu_pairs(tmp_path)[1][0] == (9, 2850.87)
    assert dtu.dtu_image_path(tmp_path, 7, 0, 3).name == "rect_001_3_r5000.png"
    assert dtu.dtu_image_path(tmp_path, 7, 48, 6).parent.name == "scan7_train"


def test_dtu_raw_crop_matches_cv2_nearest():
    raw = np.random.default_rng(5).uniform(size=(1200, 1600)).astype(np.float32)
    half = cv2.resize(raw, (800, 600), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(half, raw[::2, ::2])


def test_dtu_layout_round_trip(tmp_path):
    width, height = dtu.DTU_IMAGE_SIZE
    K = np.array([[1446.2, 0.0, 331.6], [0.0, 1441.6, 265.5], [0.0, 0.0, 1.0]])
    views = [
        View(f"{v:08d}", None, K, _cam_from_world(t=(v, 0, 600)), width, height, 425.0, 935.0)
        for v in range(2)
    ]
    pairs = {0: [(1, 10.0)], 1: [(0, 10.0)]}
    dtu.write_dtu_cameras(tmp_path, views, pairs)
    rng = np.random.default_rng(6)
    depth = rng.uniform(450, 900, (height, width)).astype(np.float32)
    depth[:100, :50] = 0.0
    image = rng.integers(0, 256, (height, width, 3)).astype(np.uint8)
    dtu.write_dtu_sample(tmp_path, 3, 0, image, depth)
    dtu.write_dtu_sample(tmp_path, 3, 1, [image, image[::-1]], depth, write_raw=False)

    cam = dtu.read_dtu_cam(tmp_path, 1)
    np.testing.assert_array_equal(cam.K, K)
    np.testing.assert_array_equal(cam.cam_from_world, views[1].cam_from_world)
    dmin, dmax = cam.depth_range(dtu.DTU_DEPTH_NUM, dtu.DTU_INTERVAL_SCALE)
    assert dmin == 425.0 and dmax == pytest.approx(935.0)
    assert (
        len((tmp_path / "Cameras/train/00000000_cam.txt").read_text().split("\n")[11].split()) == 2
    )
    assert dtu.read_dtu_pairs(tmp_path) == pairs
    low = read_pfm(tmp_path / "Depths/scan3_train/depth_map_0000.pfm")
    assert low.shape == (128, 160)
    assert read_pfm(tmp_path / "Depths_raw/scan3/depth_map_0000.pfm").shape == (1200, 1600)

    full, valid = dtu.read_dtu_depth(tmp_path, 3, 0)
    np.testing.assert_array_equal(full, depth)
    np.testing.assert_array_equal(valid, depth > 0)
    coarse, coarse_valid = dtu.read_dtu_depth(tmp_path, 3, 0, full_res=False)
    np.testing.assert_array_equal(coarse, np.repeat(np.repeat(depth[::4, ::4], 4, 0), 4, 1))
    assert coarse.shape == (512, 640) and not coarse_valid[:100, :48].any()
    assert dtu.dtu_has_full_res_depth(tmp_path, 3, 0)
    assert not dtu.dtu_has_full_res_depth(tmp_path, 3, 1)
    np.testing.assert_array_equal(dtu.read_dtu_depth(tmp_path, 3, 1)[0], coarse)

    for light in range(7):
        np.testing.assert_array_equal(read_image(dtu.dtu_image_path(tmp_path, 3, 0, light)), image)
    np.testing.assert_array_equal(read_image(dtu.dtu_image_path(tmp_path, 3, 1, 1)), image[::-1])
    assert not dtu.dtu_image_path(tmp_path, 3, 1, 2).exists()

    assert dtu.dtu_scans_present(tmp_path, "val") == [3]
    assert dtu.dtu_scans_present(tmp_path, "train") == []
    (tmp_path / "lists").mkdir()
    (tmp_path / "lists" / "mine.txt").write_text("scan3\n4\n")
    assert dtu.dtu_scans_present(tmp_path, "mine") == [3]
    with pytest.raises(ValueError, match="train"):
        dtu.dtu_scans_present(tmp_path, "nope")
    with pytest.raises(RaymvsError, match="depth_map_0005.pfm"):
        dtu.read_dtu_depth(tmp_path, 3, 5)
