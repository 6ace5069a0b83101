"""Free-field calibration tables: per-throttle dB spectra of the vehicle with no wall.

File format (``.npz``, format version 1)
----------------------------------------
A numpy ``.npz`` archive (a zip of ``.npy`` arrays, loaded with ``allow_pickle=False``):

========================  ===============  ==============================================
array                     shape / dtype    meaning
========================  ===============  ==============================================
``meta``                  0-d str          JSON: ``format``, ``format_version``,
                                           ``sample_rate_hz``, ``nfft``, ``hop``,
                                           ``averaging``, ``paper_nfft``, ``cfar`` settings,
                                           ``created_utc``, ``sources``, ``software``;
                                           optional ``calibration_height_m`` and
                                           ``wall_geometry`` (below)
``duties``                (R,) float64     throttle of each row, strictly increasing, [0, 1]
``spectra_db``            (R, B) float64   Welch PSD, dB re 1 FS²/Hz, B = nfft/2 + 1
``broadband_db``          (R, B) float64   the broadband part: ``min(spectrum, running median)``;
                                           ``spectra_db - broadband_db`` is the tonal excess
``tonal_mask``            (R, B) bool      bins of tonal lines in each row
``tonal_scale``           (R-1,) float64   frequency ratio by which the rotor lines move
                                           from each row to the next (rpm ratio)
``paper_spectra_db``      (R, 513) float64 1024-point Welch spectra for ``--method paper``
``n_segments``            (R,) int64       segments averaged into each row
``cfar_window_s``         (W,) float64     averaging windows the threshold was learned for
``cfar_z_threshold``      (W,) float64     detection threshold on the normalised ripple
                                           power ``z`` for each window
========================  ===============  ==============================================

``meta["cfar"]["clutter"]`` (or null): the clutter map of :mod:`companion.estimation.calibrate`,
``{"delays_s": [[lo, hi], ...], "z_threshold": [...]}``: delay ranges at the first
row's rpm where the vehicle's own residue sits, and their threshold per CFAR window;
optionally ``"z_threshold_by_range": [[...], ...]`` (ranges x windows), each range's own
(tables made before it use the common one for every range).

``meta["cfar"]["bands"]`` (optional, a list): for each low band (from ``min_frequency_hz`` up
to ``max_frequency_hz``), ``{"max_frequency_hz", "n_cells", "z_threshold": [...],
"level_change_db": [...], "windows": [...], "clutter"}``: its own thresholds per CFAR
window, learned as the whole band's are (``sub_bands`` in the estimator settings).

``meta["wall_geometry"]`` (optional, ``companion calibrate --wall-distance-m``): the
effective source position learned from recordings at measured wall distances,
``{"source_axial_m", "source_lateral_m", "walls": [...]}``; the estimator maps delays to
distances with it instead of the configured ``source_axial_m`` / ``source_lateral_m``.

A table only fits audio of its own sample rate; :meth:`FreeFieldTable.check_audio`
raises :class:`~companion.errors.TableMismatchError` otherwise.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import secrets
import tokenize
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.errors import TableError, TableMismatchError

FORMAT = "acoustic-wall-free-field-table"
FORMAT_VERSION = 1
PAPER_NFFT = 1024

_ARRAYS = ("duties", "spectra_db", "broadband_db", "tonal_mask", "tonal_scale", "paper_spectra_db",
           "n_segments", "cfar_window_s", "cfar_z_threshold")


@dataclass(frozen=True, eq=False)
class FreeFieldTable:
    """An immutable free-field table (see the module docstring for the fields)."""

    sample_rate_hz: float
    nfft: int
    duties: np.ndarray
    spectra_db: np.ndarray
    broadband_db: np.ndarray
    tonal_mask: np.ndarray
    tonal_scale: np.ndarray
    paper_spectra_db: np.ndarray
    n_segments: np.ndarray
    cfar_window_s: np.ndarray
    cfar_z_threshold: np.ndarray
    cfar: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        r, b = self.spectra_db.shape
        problems = []
        if self.nfft // 2 + 1 != b:
            problems.append(f"spectra have {b} bins, nfft {self.nfft} needs {self.nfft // 2 + 1}")
        if self.duties.shape != (r,):
            problems.append("duties do not match the number of rows")
        if r < 1:
            problems.append("no rows")
        if np.any(np.diff(self.duties) <= 0):
            problems.append("duties are not strictly increasing")
        if np.any((self.duties < 0) | (self.duties > 1)):
            problems.append("duties outside [0, 1]")
        for name in ("broadband_db", "tonal_mask"):
            if getattr(self, name).shape != (r, b):
                problems.append(f"{name} has shape {getattr(self, name).shape}, expected {(r, b)}")
        if self.tonal_scale.shape != (max(r - 1, 0),) or np.any(self.tonal_scale <= 0):
            problems.append("tonal_scale does not match the rows")
        if self.paper_spectra_db.shape != (r, PAPER_NFFT // 2 + 1):
            problems.append("paper_spectra_db has the wrong shape")
        if self.cfar_window_s.shape != self.cfar_z_threshold.shape or self.cfar_window_s.ndim != 1:
            problems.append("cfar arrays do not match")
        for name in ("spectra_db", "broadband_db", "paper_spectra_db", "cfar_z_threshold"):
            if not np.all(np.isfinite(getattr(self, name))):
                problems.append(f"{name} is not finite")
        geo = self.meta.get("wall_geometry") if isinstance(self.meta, dict) else None
        if geo is not None:
            try:
                s_m, h_m = float(geo["source_axial_m"]), float(geo["source_lateral_m"])
                if not (0.0 < s_m <= 2.0 and 0.0 <= h_m <= 2.0):
                    raise ValueError
            except (TypeError, KeyError, ValueError):
                problems.append("wall_geometry is not a source position in metres")
        clutter = self.cfar.get("clutter") if isinstance(self.cfar, dict) else None
        if clutter is not None and not self._is_clutter_map(clutter):
            problems.append("cfar.clutter is not a clutter map")
        comb = self.cfar.get("line_comb_s") if isinstance(self.cfar, dict) else None
        if comb is not None and not _is_delay_ranges(comb):
            problems.append("cfar.line_comb_s is not a list of delay ranges")
        bands = self.cfar.get("bands") if isinstance(self.cfar, dict) else None
        if bands:
            try:
                for b in bands:
                    thr = np.asarray(b["z_threshold"], dtype=float)
                    if not (float(b["max_frequency_hz"]) > 0.0 and int(b["n_cells"]) > 0
                            and thr.shape == self.cfar_window_s.shape and np.all(np.isfinite(thr))
                            and (b.get("clutter") is None or self._is_clutter_map(b["clutter"]))
                            and (b.get("line_comb_s") is None
                                 or _is_delay_ranges(b["line_comb_s"]))):
                        raise ValueError
            except (TypeError, KeyError, ValueError, AttributeError):
                problems.append("cfar.bands are not low-band thresholds")
        if problems:
            raise TableError("invalid free-field table: " + "; ".join(problems))
        for name in _ARRAYS:
            getattr(self, name).setflags(write=False)

    def _is_clutter_map(self, clutter) -> bool:
        try:
            thr = np.asarray(clutter["z_threshold"], dtype=float)
            ok = bool(_is_delay_ranges(clutter["delays_s"])
                      and thr.shape == self.cfar_window_s.shape and np.all(np.isfinite(thr)))
            if ok and clutter.get("z_threshold_by_range") is not None:
                by = np.asarray(clutter["z_threshold_by_range"], dtype=float)
                ok = by.shape == (len(clutter["delays_s"]), thr.size) and bool(np.all(np.isfinite(by)))
            return ok
        except (TypeError, KeyError, ValueError, AttributeError):
            return False

    # ------------------------------------------------------------------ lookup
    @property
    def n_rows(self) -> int:
        return int(self.duties.shape[0])

    @property
    def freqs_hz(self) -> np.ndarray:
        return np.fft.rfftfreq(self.nfft, 1.0 / self.sample_rate_hz)

    def covers(self, duty: float, tolerance: float) -> bool:
        """Whether ``duty`` lies within the rows' range widened by ``tolerance``."""
        return self.duties[0] - tolerance <= duty <= self.duties[-1] + tolerance

    def _bracket(self, duty: float):
        """``(i, w)``: ``duty`` lies at fraction ``w`` from row ``i`` to row ``i + 1``;
        ``w`` is None on (or beyond) a row, when ``i`` is that row."""
        d = self.duties
        if d.shape[0] == 1 or duty <= d[0]:
            return 0, None
        if duty >= d[-1]:
            return d.shape[0] - 1, None
        i = int(np.searchsorted(d, duty)) - 1
        w = (duty - d[i]) / (d[i + 1] - d[i])
        if w < 1e-9:
            return i, None
        if w > 1 - 1e-9:
            return i + 1, None
        return i, float(w)

    def reference_db_at(self, duty: float) -> np.ndarray:
        """Free-field spectrum expected at ``duty``, dB, shape (B,).

        On a row (or beyond the end rows) it is that row. Between rows the broadband
        parts are interpolated in dB and the rotor lines of both rows are first moved
        to the rpm at ``duty`` (see :func:`reference_between_rows`), so that a line
        at its current frequency meets a line in the reference, not two half-height
        lines at the neighbouring rows' frequencies.
        """
        i, w = self._bracket(duty)
        if w is None:
            return self.spectra_db[i]
        return reference_between_rows(self.spectra_db[i], self.broadband_db[i], self.tonal_mask[i],
                                      self.spectra_db[i + 1], self.broadband_db[i + 1],
                                      self.tonal_mask[i + 1], float(self.tonal_scale[i]), w)

    def tonal_mask_at(self, duty: float) -> np.ndarray:
        """Bins where rotor or PWM lines are expected at ``duty``, shape (B,) bool.

        The two rows around ``duty`` each contribute their lines moved by the rpm ratio
        to ``duty`` (geometric interpolation of the row-to-row ratio), and the lines the
        two rows share unmoved (fixed-frequency PWM whine). On a row this is that row's
        mask.
        """
        i, w = self._bracket(duty)
        if w is None:
            return self.tonal_mask[i]
        return between_rows_mask(self.tonal_mask[i], self.tonal_mask[i + 1],
                                 float(self.tonal_scale[i]), w)

    def nearest_paper_row_db(self, duty: float) -> np.ndarray:
        """The paper's lookup: the 1024-point row whose duty is nearest, shape (513,)."""
        return self.paper_spectra_db[int(np.argmin(np.abs(self.duties - duty)))]

    def level_change_db(self, window_s: float) -> float | None:
        """The largest change of the band level within a window of ``window_s`` that
        the vehicle's own noise makes (learned at calibration, with a margin), dB,
        interpolated in log(window); None for tables made before it was learned."""
        values = self.cfar.get("level_change_db")
        if not values or len(values) != self.cfar_window_s.size:
            return None
        known = [(w, v) for w, v in zip(self.cfar_window_s.tolist(), values) if v is not None]
        if not known:
            return None
        w, v = zip(*known)
        return float(np.interp(np.log(window_s), np.log(w), v))

    def relative_rpm(self, duty: float) -> float:
        """The rotors' rpm at ``duty`` over the first row's (from the lines' frequency
        ratios between rows; beyond the end rows, the end row's)."""
        rpm = rows_rpm(self.tonal_scale)
        i, w = self._bracket(duty)
        return float(rpm[i] if w is None else rpm[i] * float(self.tonal_scale[i]) ** w)

    def clutter_at(self, window_s: float):
        """The clutter map (``calibrate``'s delay ranges where the vehicle's own residue
        sits, at the first row's rpm, s) and its threshold on ``z`` for ``window_s``;
        None for tables without one."""
        c = self.cfar.get("clutter")
        if not c:
            return None
        return [tuple(r) for r in c["delays_s"]], self._at_window(c["z_threshold"], window_s)

    def clutter_ranges_at(self, window_s: float):
        """Each clutter range with its own threshold on ``z`` for ``window_s``,
        ``[((lo_s, hi_s), z), ...]`` (the common threshold for every range in tables
        without per-range ones); None for tables without a clutter map."""
        common = self.clutter_at(window_s)
        if common is None:
            return None
        ranges, thr = common
        by = self.cfar["clutter"].get("z_threshold_by_range")
        if by is None:
            return [(r, thr) for r in ranges]
        return [(r, self._at_window(t, window_s)) for r, t in zip(ranges, by)]

    @property
    def line_comb_delays_s(self) -> list[tuple[float, float]] | None:
        """Delay ranges where the rotor lines' comb can sit (``calibrate``'s, at the
        first row's rpm, s); None for tables made before, or without rotor lines."""
        comb = self.cfar.get("line_comb_s")
        return [tuple(r) for r in comb] if comb else None

    @property
    def sub_bands_hz(self) -> tuple[float, ...]:
        """Tops of the low bands calibration learned thresholds for, Hz (empty for tables
        made before, or too narrow to have any)."""
        bands = self.cfar.get("bands") or ()
        return tuple(float(b["max_frequency_hz"]) for b in bands)

    def for_band(self, max_frequency_hz: float) -> "FreeFieldTable":
        """This table with the thresholds, level gate and clutter map learned for the low
        band up to ``max_frequency_hz`` (one of :attr:`sub_bands_hz`): what an estimator
        over that band detects against. The spectra are the same arrays."""
        for b in self.cfar.get("bands") or ():
            if float(b["max_frequency_hz"]) == float(max_frequency_hz):
                # A band's own taper (bands from before the key: Hann's, as then).
                cfar = {**self.cfar, "bands": [], "max_frequency_hz": float(max_frequency_hz),
                        "taper_alpha": float(b.get("taper_alpha", 1.0)),
                        **{k: b.get(k) for k in ("n_cells", "level_change_db", "windows",
                                                 "clutter", "line_comb_s")}}
                return dataclasses.replace(self, cfar_z_threshold=np.asarray(
                    b["z_threshold"], dtype=float), cfar=cfar)
        raise TableError(f"the table has no thresholds for the band up to {max_frequency_hz:g} Hz "
                         "(calibrate again to use sub_bands)")

    @property
    def wall_geometry(self) -> tuple[float, float] | None:
        """The effective source ``(axial, lateral)`` behind / beside the microphone, m,
        learned from recordings at measured wall distances; None if not learned."""
        geo = self.meta.get("wall_geometry") if isinstance(self.meta, dict) else None
        if geo is None:
            return None
        return float(geo["source_axial_m"]), float(geo["source_lateral_m"])

    def z_threshold(self, window_s: float) -> float:
        """CFAR threshold on ``z`` for an averaging window, interpolated in log(window)."""
        return self._at_window(self.cfar_z_threshold, window_s)

    def _at_window(self, values, window_s: float) -> float:
        """``values`` (one per CFAR window) at ``window_s``, interpolated in log(window)."""
        return float(np.interp(np.log(window_s), np.log(self.cfar_window_s), values))

    def check_audio(self, sample_rate_hz: float) -> None:
        """Raise :class:`TableMismatchError` unless audio at ``sample_rate_hz`` fits."""
        if abs(sample_rate_hz - self.sample_rate_hz) > 1e-6:
            raise TableMismatchError(
                f"the table was calibrated at {self.sample_rate_hz:g} Hz but the audio is at "
                f"{sample_rate_hz:g} Hz: calibrate again at {sample_rate_hz:g} Hz")

    # ------------------------------------------------------------------ files
    def save(self, path) -> None:
        """Write the table to ``path`` (``.npz``), atomically: the archive is written to
        a temporary file in the same directory and renamed over ``path`` only once it
        is complete, so a failed write leaves any existing file untouched.

        Raises
        ------
        TableError
            The file cannot be written (missing directory, permissions, disk full ...).
        """
        path = Path(path)
        meta = dict(self.meta)
        meta.update(format=FORMAT, format_version=FORMAT_VERSION,
                    sample_rate_hz=self.sample_rate_hz, nfft=self.nfft, hop=self.nfft // 2,
                    averaging="welch, periodic hann, 50 % overlap, one-sided PSD",
                    paper_nfft=PAPER_NFFT, cfar=self.cfar)
        if path.is_dir():
            raise TableError(f"{path}: is a directory; give a file name for the table")
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
        try:
            # 0o666 less the umask, as for any new file; an existing table keeps its mode.
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except OSError as exc:
            raise TableError(f"{path}: cannot write the table ({_one_line(exc)})") from exc
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, meta=np.array(json.dumps(meta, sort_keys=True)),
                                    **{name: getattr(self, name) for name in _ARRAYS})
                f.flush()
                os.fsync(f.fileno())
            if path.exists():
                os.chmod(tmp, path.stat().st_mode & 0o7777)
            os.replace(tmp, path)
        except BaseException as exc:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            if isinstance(exc, OSError):
                raise TableError(f"{path}: cannot write the table ({_one_line(exc)})") from exc
            raise

    @classmethod
    def load(cls, path) -> "FreeFieldTable":
        """Read a table; any problem is a one-line :class:`TableError` naming the file."""
        path = Path(path)
        if not path.exists():
            raise TableError(f"{path}: no such calibration table")
        if path.is_dir():
            raise TableError(f"{path}: is a directory, not a calibration table")
        try:
            if not zipfile.is_zipfile(path):
                raise TableError(f"{path}: not a calibration table (not an .npz archive, "
                                 "or a truncated one)")
            with np.load(path, allow_pickle=False) as z:
                missing = [n for n in ("meta",) + _ARRAYS if n not in z.files]
                if missing:
                    raise TableError(f"{path}: not a free-field table (missing {', '.join(missing)})")
                meta = json.loads(str(z["meta"][()]))
                if not isinstance(meta, dict):
                    raise TableError(f"{path}: corrupt calibration table (meta is not a JSON object)")
                arrays = {name: np.array(z[name]) for name in _ARRAYS}
        except TableError:
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError, zlib.error,
                SyntaxError, tokenize.TokenError) as exc:
            # (numpy parses an array's header with tokenize: a damaged one raises its errors)
            raise TableError(f"{path}: corrupt calibration table ({_one_line(exc)})") from exc
        if meta.get("format") != FORMAT:
            raise TableError(f"{path}: not a free-field table (format {meta.get('format')!r})")
        if meta.get("format_version") != FORMAT_VERSION:
            raise TableError(f"{path}: table format version {meta.get('format_version')!r} is not "
                             f"supported (this version reads {FORMAT_VERSION}); calibrate again")
        try:
            return cls(sample_rate_hz=float(meta["sample_rate_hz"]), nfft=int(meta["nfft"]),
                       cfar=dict(meta.get("cfar", {})), meta=meta,
                       tonal_mask=arrays.pop("tonal_mask").astype(bool), **arrays)
        except TableError as exc:
            raise TableError(f"{path}: {exc}") from exc
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise TableError(f"{path}: corrupt calibration table ({_one_line(exc)})") from exc


def _is_delay_ranges(ranges) -> bool:
    """``ranges`` is a list of finite ``[lo, hi]`` delay pairs, s."""
    try:
        a = np.asarray(ranges, dtype=float)
    except (TypeError, ValueError):
        return False
    return bool(a.ndim == 2 and a.shape[1] == 2 and np.all(np.isfinite(a)))


def _one_line(exc: BaseException) -> str:
    """An exception's message on one line (foreign messages may span several)."""
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def rows_rpm(tonal_scale: np.ndarray) -> np.ndarray:
    """Each row's rpm over the first row's, shape (R,), from the lines' frequency ratios
    between neighbouring rows (``tonal_scale``, shape (R - 1,))."""
    return np.concatenate([[1.0], np.cumprod(tonal_scale)])


def between_rows_mask(lo: np.ndarray, hi: np.ndarray, ratio: float, w: float) -> np.ndarray:
    """Tonal bins at fraction ``w`` of the way from a row to the next, whose lines sit
    ``ratio`` times higher: both rows' lines moved there, plus the lines they share."""
    from companion.estimation.spectra import warp_mask

    return warp_mask(lo, ratio ** w) | warp_mask(hi, ratio ** (w - 1.0)) | (lo & hi)


def _warp(values: np.ndarray, ratio: float) -> np.ndarray:
    """``values`` moved to frequencies ``ratio`` times higher (zero past the end)."""
    k = np.arange(values.shape[-1], dtype=float)
    return np.interp(k / ratio, k, values, right=0.0)


def reference_between_rows(spec_lo, broad_lo, mask_lo, spec_hi, broad_hi, mask_hi,
                           ratio: float, w: float) -> np.ndarray:
    """Free-field spectrum at fraction ``w`` between two rows, dB, shape (B,).

    ``spec - broad`` is each row's tonal excess. The broadband parts and the lines
    both rows share at the same bins (PWM whine, fixed) are interpolated in dB; the
    other lines, which scale with rpm, are moved by ``ratio**w`` (from the lower row)
    and ``ratio**(w - 1)`` (from the upper row) before they are interpolated.
    """
    static = mask_lo & mask_hi
    t_lo = spec_lo - broad_lo
    t_hi = spec_hi - broad_hi
    out = (1.0 - w) * broad_lo + w * broad_hi
    out += np.where(static, (1.0 - w) * t_lo + w * t_hi, 0.0)
    out += (1.0 - w) * _warp(np.where(static, 0.0, t_lo), ratio ** w)
    out += w * _warp(np.where(static, 0.0, t_hi), ratio ** (w - 1.0))
    return out
