"""Free-field tables: file round trip, the format's golden description, load errors,
atomic saves, sample-rate mismatch and a single-row table end to end."""

from __future__ import annotations

import dataclasses
import json
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

from companion.estimation import table as table_module
from companion.errors import TableError, TableMismatchError
from companion.estimation.estimator import TAPER_ALPHA_DEFAULT, EstimatorConfig, make_estimator
from companion.estimation.table import FORMAT_VERSION, FreeFieldTable
from conftest import FS_HZ, FS_LOW_HZ, SINGLE_ROW_DUTY

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = json.loads((Path(__file__).parent / "golden" / "table_format.json").read_text())
ARRAYS = [n for n in GOLDEN["arrays"] if n != "meta"]


def _rewrite(src: Path, dst: Path, drop=(), meta_update=None, **replace):
    """Copy a table archive, dropping or replacing members (as a foreign tool might)."""
    with np.load(src, allow_pickle=False) as z:
        members = {k: z[k] for k in z.files if k not in drop}
    if meta_update is not None:
        meta = json.loads(str(members["meta"][()]))
        meta.update(meta_update)
        members["meta"] = np.array(json.dumps(meta))
    members.update(replace)
    with open(dst, "wb") as f:
        np.savez(f, **members)
    return dst


# --------------------------------------------------------------------------- round trip
@pytest.mark.parametrize("which", ["table_44k", "table_22k_single"])
def test_save_load_round_trip_keeps_every_array_and_the_meta(which, request, tmp_path):
    table = request.getfixturevalue(which)
    path = tmp_path / "t.npz"
    table.save(path)
    back = FreeFieldTable.load(path)
    assert back.sample_rate_hz == table.sample_rate_hz
    assert back.nfft == table.nfft
    for name in ARRAYS:
        a, b = getattr(table, name), getattr(back, name)
        assert a.dtype == b.dtype, name
        np.testing.assert_array_equal(a, b, err_msg=name)
        assert not b.flags.writeable, f"{name} of a loaded table is writable"
    assert back.cfar == table.cfar
    for key, value in table.meta.items():
        assert back.meta[key] == value, key
    assert back.meta["format_version"] == FORMAT_VERSION
    # Saving what was loaded gives the same table again.
    again = tmp_path / "again.npz"
    back.save(again)
    assert FreeFieldTable.load(again).meta == back.meta


def test_round_trip_keeps_the_estimates(table_44k, wall_44k, tmp_path):
    table_44k.save(tmp_path / "t.npz")
    back = FreeFieldTable.load(tmp_path / "t.npz")
    runs = [[(e.t_s, e.distance_m, e.quality)
             for e in make_estimator("default", t).process(wall_44k.samples[:FS_HZ], wall_44k.duty)]
            for t in (table_44k, back)]
    assert runs[0] == runs[1]


# --------------------------------------------------------------------------- single row
@pytest.mark.parametrize("method", ["default", "paper"])
def test_single_row_table_works_end_to_end(table_22k_single_path, wall_22k, method):
    table = FreeFieldTable.load(table_22k_single_path)
    assert table.n_rows == 1 and table.tonal_scale.shape == (0,)
    assert table.sample_rate_hz == FS_LOW_HZ
    table.check_audio(wall_22k.fs_hz)
    est = make_estimator(method, table)
    updates = [e for e in est.process(wall_22k.samples, SINGLE_ROW_DUTY)
               if e.reason != "filling window"]
    dist = np.array([e.distance_m for e in updates if e.distance_m is not None])
    assert dist.size >= 0.8 * len(updates)
    assert abs(np.median(dist) - wall_22k.distance_m) <= 0.01


def test_single_row_table_refuses_a_far_throttle_but_takes_a_near_one(table_22k_single):
    assert table_22k_single.covers(SINGLE_ROW_DUTY, 0.025)
    assert table_22k_single.covers(SINGLE_ROW_DUTY + 0.02, 0.025)
    assert not table_22k_single.covers(SINGLE_ROW_DUTY + 0.1, 0.025)


# --------------------------------------------------------------------------- mismatch
def test_check_audio_refuses_another_sample_rate(table_44k):
    table_44k.check_audio(FS_HZ)
    for fs in (48000, 22050, 44099):
        with pytest.raises(TableMismatchError, match=r"44100 Hz.*audio is at"):
            table_44k.check_audio(fs)


def test_a_table_fits_only_the_band_taper_it_learned_its_thresholds_with(table_44k):
    # Calibrated with the default taper, and estimated with the table's when unset.
    assert table_44k.cfar["taper_alpha"] == TAPER_ALPHA_DEFAULT == 0.75
    assert EstimatorConfig().taper_alpha is None
    est = make_estimator("default", table_44k, EstimatorConfig())
    assert est.config.taper_alpha == 0.75
    make_estimator("default", table_44k, EstimatorConfig(taper_alpha=0.75))
    with pytest.raises(TableMismatchError, match=r"taper_alpha = 0\.75, the settings ask for "
                                                 r"1: calibrate again"):
        make_estimator("default", table_44k, EstimatorConfig(taper_alpha=1.0))
    # Tables from before the setting have no key: they were all learned with Hann's,
    # and keep working with it.
    old = dataclasses.replace(table_44k, cfar={k: v for k, v in table_44k.cfar.items()
                                               if k != "taper_alpha"})
    est = make_estimator("default", old, EstimatorConfig())
    assert est.config.taper_alpha == 1.0
    assert np.array_equal(est.analyser.taper, np.hanning(est.analyser.band.size + 2)[1:-1])
    with pytest.raises(TableMismatchError, match=r"taper_alpha = 1, the settings ask for 0\.75"):
        make_estimator("default", old, EstimatorConfig(taper_alpha=0.75))
    # The low bands keep Hann's, whatever the whole band's (bands.band_config).
    assert table_44k.sub_bands_hz
    for top_hz in table_44k.sub_bands_hz:
        assert table_44k.for_band(top_hz).cfar["taper_alpha"] == 1.0
    make_estimator("default", table_44k, EstimatorConfig(sub_bands=True))


# --------------------------------------------------------------------------- load errors
def _corrupt_cases(src: Path, d: Path):
    good = src.read_bytes()
    (d / "text.npz").write_text("duty,spectrum\n0.5,1 2 3\n")
    (d / "truncated.npz").write_bytes(good[: len(good) // 2])
    (d / "empty.npz").write_bytes(b"")
    flipped = bytearray(good)
    for i in range(len(good) // 3, len(good) // 3 + 64):
        flipped[i] ^= 0x5A
    (d / "bitrot.npz").write_bytes(bytes(flipped))
    with zipfile.ZipFile(d / "other_zip.npz", "w") as z:
        z.writestr("readme.txt", "not a table")
    (d / "a_directory.npz").mkdir()
    _rewrite(src, d / "missing_arrays.npz", drop=("tonal_mask", "cfar_z_threshold"))
    _rewrite(src, d / "no_meta.npz", drop=("meta",))
    _rewrite(src, d / "version_2.npz", meta_update={"format_version": 2})
    _rewrite(src, d / "other_format.npz", meta_update={"format": "something-else"})
    _rewrite(src, d / "meta_not_json.npz", meta=np.array("{not json"))
    _rewrite(src, d / "meta_a_list.npz", meta=np.array("[1, 2]"))
    _rewrite(src, d / "no_sample_rate.npz", meta_update={"sample_rate_hz": None})
    with np.load(src) as z:
        _rewrite(src, d / "wrong_shape.npz", duties=z["duties"][:1])
        _rewrite(src, d / "not_finite.npz", spectra_db=np.full_like(z["spectra_db"], np.nan))
    _rewrite(src, d / "object_array.npz", duties=np.array([0.5, None], dtype=object))


LOAD_ERRORS = {
    "does_not_exist.npz": "no such calibration table",
    "a_directory.npz": "is a directory",
    "text.npz": "not an .npz archive",
    "truncated.npz": "truncated",
    "empty.npz": "not an .npz archive",
    "bitrot.npz": "corrupt",
    "other_zip.npz": "missing",
    "missing_arrays.npz": "missing tonal_mask, cfar_z_threshold",
    "no_meta.npz": "missing meta",
    "version_2.npz": "format version 2 is not supported",
    "other_format.npz": "not a free-field table",
    "meta_not_json.npz": "corrupt",
    "meta_a_list.npz": "corrupt",
    "no_sample_rate.npz": "corrupt",
    "wrong_shape.npz": "duties",
    "not_finite.npz": "spectra_db is not finite",
    "object_array.npz": "corrupt",
}


@pytest.fixture(scope="module")
def corrupt_dir(table_44k_path, tmp_path_factory):
    d = tmp_path_factory.mktemp("corrupt")
    _corrupt_cases(table_44k_path, d)
    return d


@pytest.mark.parametrize("name, message", LOAD_ERRORS.items(), ids=list(LOAD_ERRORS))
def test_bad_table_files_give_a_one_line_error_naming_the_file(corrupt_dir, name, message):
    path = corrupt_dir / name
    with pytest.raises(TableError) as info:
        FreeFieldTable.load(path)
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith(f"{path}: ")
    assert message in text


# --------------------------------------------------------------------------- golden format
def _expected_shape(symbols, table):
    values = {"R": table.n_rows, "R-1": table.n_rows - 1, "B": table.nfft // 2 + 1,
              "W": table.cfar_window_s.shape[0]}
    return tuple(values.get(s, s) for s in symbols)


@pytest.mark.parametrize("which", ["table_44k", "table_22k_single"])
def test_file_format_matches_the_golden_description(which, request, tmp_path):
    """An accidental format change (a renamed, added or retyped array, another meta
    key) fails here; a deliberate one bumps FORMAT_VERSION and this golden file."""
    table = request.getfixturevalue(which)
    path = tmp_path / "t.npz"
    table.save(path)
    assert table_module.FORMAT == GOLDEN["format"]
    assert table_module.FORMAT_VERSION == GOLDEN["format_version"]
    with zipfile.ZipFile(path) as z:
        assert sorted(z.namelist()) == sorted(f"{n}.npy" for n in GOLDEN["arrays"])
    with np.load(path, allow_pickle=False) as z:
        for name, spec in GOLDEN["arrays"].items():
            a = z[name]
            assert a.dtype.str.startswith(spec["dtype"]), (name, a.dtype.str)
            assert a.shape == _expected_shape(spec["shape"], table), name
        meta = json.loads(str(z["meta"][()]))
    assert sorted(meta) == sorted(GOLDEN["meta_keys"])
    assert meta["format"] == GOLDEN["format"] and meta["format_version"] == GOLDEN["format_version"]
    assert meta["nfft"] == table.nfft and meta["sample_rate_hz"] == table.sample_rate_hz


_DOC_DTYPES = "|".join(sorted(set(GOLDEN["doc_dtypes"].values())))


def _documented_arrays(text: str) -> dict[str, tuple[str, tuple]]:
    """``{name: (dtype, shape)}`` from the rows of a format table in RST or Markdown:
    a row starts with the array name in backticks and holds a dtype word."""
    rows = {}
    for line in text.splitlines():
        m = re.match(r"^\s*\|?\s*`{1,2}(\w+)`{1,2}\s*\|?\s*(.*)$", line)
        if not m:
            continue
        rest = m.group(2)
        dtype = re.search(rf"\b({_DOC_DTYPES})\b", rest)
        if not dtype:
            continue
        shape = re.search(r"\(([^)]*)\)", rest[:dtype.start()])
        dims = tuple(s.strip() for s in shape.group(1).split(",") if s.strip()) if shape else ()
        rows[m.group(1)] = (dtype.group(1), dims)
    return rows


def _golden_doc_rows():
    out = {}
    for name, spec in GOLDEN["arrays"].items():
        dims = tuple(str(s) for s in spec["shape"])
        out[name] = (GOLDEN["doc_dtypes"][spec["dtype"]], dims)
    return out


@pytest.mark.parametrize("source", ["companion/estimation/table.py", "docs/calibration.md"])
def test_format_documentation_matches_the_golden_description(source):
    path = ROOT / source
    text = table_module.__doc__ if source.endswith(".py") else path.read_text()
    documented = _documented_arrays(text)
    assert documented, f"{source} has no table-format table"
    # "(R-1,)" and "(R - 1,)" are the same shape.
    norm = {k: (d, tuple(s.replace(" ", "") for s in dims)) for k, (d, dims) in documented.items()}
    assert norm == _golden_doc_rows()
    for key in GOLDEN["meta_keys"]:
        assert f"`{key}`" in text, f"meta key {key!r} is not documented in {source}"


# --------------------------------------------------------------------------- saving
def test_save_is_atomic_a_failing_write_leaves_the_old_file(table_44k, table_22k_single,
                                                            tmp_path, monkeypatch):
    path = tmp_path / "table.npz"
    table_22k_single.save(path)
    before = path.read_bytes()

    def disk_full(f, **arrays):
        f.write(b"PK\x03\x04 half an archive")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(table_module.np, "savez_compressed", disk_full)
    with pytest.raises(TableError, match=r"table\.npz: cannot write the table .*No space left"):
        table_44k.save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.npz"]   # no temporary left

    def interrupted(f, **arrays):
        f.write(b"PK\x03\x04")
        raise KeyboardInterrupt

    monkeypatch.setattr(table_module.np, "savez_compressed", interrupted)
    with pytest.raises(KeyboardInterrupt):
        table_44k.save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.npz"]

    monkeypatch.undo()
    table_44k.save(path)                      # a good save does replace it
    assert FreeFieldTable.load(path).n_rows == table_44k.n_rows


def test_save_to_a_missing_directory_or_a_directory_is_a_table_error(table_22k_single, tmp_path):
    with pytest.raises(TableError, match="cannot write the table"):
        table_22k_single.save(tmp_path / "no" / "such" / "dir" / "t.npz")
    with pytest.raises(TableError, match="is a directory"):
        table_22k_single.save(tmp_path)


def test_overwriting_keeps_the_file_mode(table_22k_single, tmp_path):
    path = tmp_path / "t.npz"
    table_22k_single.save(path)
    path.chmod(0o640)
    table_22k_single.save(path)
    assert path.stat().st_mode & 0o777 == 0o640

