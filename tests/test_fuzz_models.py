"""Property-based fuzzing (hypothesis) of COLMAP model files (issue 38, item 4): a model cut at any
offset (in the header, mid-record, at the last byte) or with any value in a count is refused with
one line naming the file before pycolmap reads it — pycolmap itself allocated 22 GB for an empty
points3D.bin and loaded a file cut by one byte as if whole — or, when every count fits the file,
loads or is refused with one line. Models are real: written by `fmrt-sfm reconstruct` (SIFT on
five demo photos) and by pycolmap (a rig of three cameras)."""
from __future__ import annotations

import shutil
import struct
import tempfile
from pathlib import Path

import pycolmap
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fmrt_sfm.io.colmap_model import DamagedModelError, check_model, read_model
from fmrt_sfm.sfm.reconstruct import ReconstructOptions, reconstruct

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                            HealthCheck.function_scoped_fixture])
DEMO = Path(__file__).resolve().parents[1] / "fmrt_sfm" / "demo" / "lund" / "images"
BIN = ("cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin")
TXT = tuple(f.replace(".bin", ".txt") for f in BIN)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """{"reconstruct": OUT/model, "rig": a pycolmap-written model with a three-camera rig} (binary),
    and their text versions."""
    root = tmp_path_factory.mktemp("models")
    imgs = root / "imgs"
    imgs.mkdir()
    for i in range(1, 6):
        shutil.copy(DEMO / f"{i:02d}.jpg", imgs / f"{i:02d}.jpg")
    s = reconstruct(imgs, root / "rec", ReconstructOptions(matcher="sift", pairs="exhaustive", mapping_threads=1),
                    progress=False)
    assert s["images_registered"] >= 3 and s["points3D"] > 50
    rec = pycolmap.Reconstruction()
    for cid, model in ((1, pycolmap.CameraModelId.PINHOLE), (2, pycolmap.CameraModelId.OPENCV),
                       (3, pycolmap.CameraModelId.SIMPLE_RADIAL)):
        rec.add_camera(pycolmap.Camera.create_from_model_id(cid, model, 100.0, 64, 48))
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=1))
    rig.add_sensor(pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=2), pycolmap.Rigid3d())
    rig.add_sensor(pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=3), None)
    rec.add_rig(rig)
    rec.add_rig(pycolmap.Rig(rig_id=2))
    (root / "rig").mkdir()
    rec.write_binary(str(root / "rig"))
    out = {"reconstruct": root / "rec" / "model", "rig": root / "rig"}
    for k in list(out):
        t = root / f"{k}-text"
        t.mkdir()
        pycolmap.Reconstruction(str(out[k])).write_text(str(t))
        out[f"{k}-text"] = t
    for d in out.values():  # the undamaged models pass the check and load
        check_model(d)
        read_model(d)
    return out


def _copy(src: Path, dst: Path, ext: str) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        if f.suffix == ext:
            shutil.copy(f, dst / f.name)
    return dst


def _cut(size: int, where: str, frac: float) -> int:
    """A cut length in the offset class ``where``: inside the 8-byte header, mid-record, or the
    last byte removed."""
    if where == "header":
        return min(int(frac * 8), size - 1)
    if where == "end":
        return size - 1
    return min(8 + int(frac * max(size - 9, 0)), size - 1)  # an 8-byte file (no records) has no middle


def _one_line(e: Exception, folder: Path) -> None:
    msg = str(e)
    assert "\n" not in msg and str(folder) in msg, msg


@SETTINGS
@given(which=st.sampled_from(["reconstruct", "rig"]), name=st.sampled_from(BIN),
       where=st.sampled_from(["header", "mid", "end"]), frac=st.floats(0, 1))
@pytest.mark.slow
def test_a_cut_binary_model_file_is_refused_before_pycolmap_reads_it(models, which, name, where, frac):
    with tempfile.TemporaryDirectory() as d:
        m = _copy(models[which], Path(d) / "m", ".bin")
        data = (m / name).read_bytes()
        (m / name).write_bytes(data[:_cut(len(data), where, frac)])
        with pytest.raises(DamagedModelError) as e:
            check_model(m)  # pure Python: pycolmap has not seen the file
        _one_line(e.value, m / name)


@SETTINGS
@given(which=st.sampled_from(["reconstruct-text", "rig-text"]), name=st.sampled_from(TXT), frac=st.floats(0, 1))
def test_a_cut_text_model_file_is_refused(models, which, name, frac):
    with tempfile.TemporaryDirectory() as d:
        m = _copy(models[which], Path(d) / "m", ".txt")
        data = (m / name).read_bytes()
        n = int(frac * (len(data) - 1))
        (m / name).write_bytes(data[:n])
        if n > 0 or name != "points3D.txt":  # COLMAP's header states the count and every line ends
            with pytest.raises(DamagedModelError) as e:
                check_model(m)
            _one_line(e.value, m / name)
        else:  # an empty points3D.txt is how a model of known poses is given by hand
            rec = read_model(m)
            assert rec.num_points3D() == 0 and rec.num_images() == pycolmap.Reconstruction(str(models[which])).num_images()


def _count_offsets(m: Path):
    """(file, offset, struct format) of count fields: each file's record count and the first
    record's variable count (parameters by camera model, 2D points, track length, sensors, data ids)."""
    out = [(f, 0, "<Q") for f in BIN]
    data = (m / "images.bin").read_bytes()
    if struct.unpack_from("<Q", data)[0]:
        end = data.index(b"\0", 8 + 64)
        out.append(("images.bin", end + 1, "<Q"))
    if struct.unpack_from("<Q", (m / "points3D.bin").read_bytes())[0]:
        out.append(("points3D.bin", 8 + 43, "<Q"))
    out += [("cameras.bin", 8 + 4, "<i"), ("rigs.bin", 8 + 4, "<I")]
    if struct.unpack_from("<Q", (m / "frames.bin").read_bytes())[0]:
        out.append(("frames.bin", 8 + 64, "<I"))
    return out


@SETTINGS
@given(which=st.sampled_from(["reconstruct", "rig"]), pick=st.integers(0, 100),
       value=st.one_of(st.integers(0, 16), st.integers(0, 2 ** 32 - 1), st.integers(0, 2 ** 64 - 1),
                       st.sampled_from([2 ** 31 - 1, 2 ** 32 - 1, 2 ** 63, 2 ** 64 - 1])))
def test_any_value_in_a_count_gives_a_model_or_one_line(models, which, pick, value):
    with tempfile.TemporaryDirectory() as d:
        m = _copy(models[which], Path(d) / "m", ".bin")
        name, off, fmt = (offs := _count_offsets(m))[pick % len(offs)]
        data = bytearray((m / name).read_bytes())
        if off + struct.calcsize(fmt) > len(data):
            return
        bits = 8 * struct.calcsize(fmt)
        v = value % (1 << bits)
        if fmt == "<i" and v >= 1 << 31:
            v -= 1 << 32
        struct.pack_into(fmt, data, off, v)
        (m / name).write_bytes(bytes(data))
        try:
            read_model(m)
        except DamagedModelError as e:
            _one_line(e, m)


@SETTINGS
@given(which=st.sampled_from(["reconstruct", "rig"]), name=st.sampled_from(BIN), frac=st.floats(0, 1),
       junk=st.binary(min_size=1, max_size=16))
def test_random_bytes_anywhere_give_a_model_or_one_line(models, which, name, frac, junk):
    with tempfile.TemporaryDirectory() as d:
        m = _copy(models[which], Path(d) / "m", ".bin")
        data = bytearray((m / name).read_bytes())
        off = int(frac * (len(data) - 1))
        data[off:off + len(junk)] = junk[:len(data) - off]
        (m / name).write_bytes(bytes(data))
        try:
            read_model(m)
        except DamagedModelError as e:
            _one_line(e, m)


token = st.one_of(st.integers(-2, 2 ** 65).map(str), st.sampled_from(["", "x", "nan", "CAMERA", "PINHOLE", "-1"]))


@SETTINGS
@given(which=st.sampled_from(["reconstruct-text", "rig-text"]), name=st.sampled_from(TXT), line=st.floats(0, 1),
       field=st.integers(0, 40), tok=token)
def test_any_field_of_a_text_model_gives_a_model_or_one_line(models, which, name, line, field, tok):
    with tempfile.TemporaryDirectory() as d:
        m = _copy(models[which], Path(d) / "m", ".txt")
        lines = (m / name).read_text().split("\n")
        data = [i for i, ln in enumerate(lines) if ln and not ln.startswith("#")]
        if not data:
            return
        i = data[int(line * (len(data) - 1))]
        f = lines[i].split(" ")
        f[field % len(f)] = tok
        lines[i] = " ".join(f)
        (m / name).write_text("\n".join(lines))
        try:
            read_model(m)
        except DamagedModelError as e:
            _one_line(e, m)
