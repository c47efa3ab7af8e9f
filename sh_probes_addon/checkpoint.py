"""Checkpoints of a running bake, bpy-free: every finished render batch on disk, so a killed bake resumes.

A checkpoint is a folder (``VOL.exr.partial/`` next to the CLI's output) holding ``manifest.json``, the
bake's inputs (scene hash, volume transform, every setting, the capture path, the render batches, the
scene's light paths and lamps, the Blender version), and one batch file ``chunk_NNNNNN.bin`` per
finished render batch (the file name is the historical one, kept so older checkpoints resume). Every
file is written atomically (``volume.write_atomic``: temporary file, fsync, rename), so a kill leaves
either the whole file or none. A batch file is ``MAGIC``, the SHA-256 of the manifest it belongs to,
the SHA-256 of its payload and the payload, a ``numpy.savez`` archive of the batch's arrays and its
JSON notes; a file whose magic, digests, names or shapes disagree is refused (and the batch rendered
again), never trusted. A render batch's result depends only on the bake's inputs and its own number
(``partition``: fixed probes, fixed seed), so batches read back from a checkpoint and batches rendered
after the resume give the same bits as one uninterrupted bake.

Checkpoints of versions before the rename of "chunk" say ``render_chunks`` in the manifest, ``chunk``
in its settings (for ``part``) and in a batch file's notes; they are read as the current names, and a
resumed checkpoint keeps its own manifest, so its batch files' manifest digests still match. Checkpoints
of versions before the visibility grid have no ``visibility_refinement`` setting and store a batch's
``lamp_visibility`` as (lamps, probes): they resume as refinement (1, 1, 1), whose batches are
(lamps, probes, 1), the same values; a bake at another refinement is refused (or discards them) as for
any other setting.
"""

import glob
import hashlib
import io
import json
import os
import re
import shutil
import zipfile

import numpy as np

from .errors import BakeError
from .volume import write_atomic

__all__ = [
    "FORMAT",
    "MAGIC",
    "checkpoint_folder",
    "volume_checkpoint_folder",
    "read_manifest",
    "bake_manifest",
    "manifest_difference",
    "Checkpoint",
    "BATCH_FILE_PREFIX",
]

FORMAT = "sh_probes-checkpoint-1"
MAGIC = b"SHPCKPT1"
MANIFEST_NAME = "manifest.json"
FOLDER_SUFFIX = ".partial"
_DIGEST_BYTES = 32
_NOTES = "notes_json"  # the payload member holding the batch's JSON notes
# Settings added after checkpoints were first written, with the value that bakes what older versions baked.
_SETTINGS_BEFORE_THEY_EXISTED = {"visibility_refinement": [1, 1, 1]}
BATCH_FILE_PREFIX = "chunk_"  # batch files are chunk_NNNNNN.bin, the name older checkpoints have too


def checkpoint_folder(output_path):
    """The checkpoint folder of a bake written to ``output_path``: ``output_path`` + '.partial'."""
    return os.fspath(output_path) + FOLDER_SUFFIX


def volume_checkpoint_folder(blend_path, volume_name):
    """The checkpoint folder of the bake of volume ``volume_name`` of the saved file ``blend_path``
    (the panel's bakes, which write no file): '<blend>.sh_probes.<volume>.partial' beside it."""
    safe = re.sub(r"[^\w.-]", "_", volume_name)[:64]
    tag = hashlib.sha256(volume_name.encode("utf-8")).hexdigest()[:8]  # names differing in unsafe characters
    return f"{os.fspath(blend_path)}.sh_probes.{safe}.{tag}{FOLDER_SUFFIX}"


def read_manifest(folder):
    """The manifest of the checkpoint in ``folder`` (a dict), or None when there is none or it is unreadable."""
    try:
        with open(os.path.join(os.fspath(folder), MANIFEST_NAME), "rb") as handle:
            manifest = json.loads(handle.read().decode("utf-8"))
    except (OSError, ValueError):
        return None
    return manifest if isinstance(manifest, dict) and manifest.get("format") == FORMAT else None


def bake_manifest(scene_hash, world_from_grid, settings, blender_version, capture_path, probes_per_render,
                  render_batch_count, light_paths, lamps):
    """The manifest of a bake: JSON-ready, with ``world_from_grid`` (4, 4) as exact float64 values,
    ``settings`` a ``BakeSettings.to_dict()``, ``light_paths`` the scene's Cycles light-path settings
    and ``lamps`` their ``Lamp.to_dict()`` list."""
    return {
        "format": FORMAT,
        "blender_version": str(blender_version),
        "scene_hash": str(scene_hash),
        "world_from_grid": np.asarray(world_from_grid, dtype=np.float64).tolist(),
        "settings": json.loads(json.dumps(settings)),
        "capture_path": str(capture_path),
        "probes_per_render": int(probes_per_render),
        "render_batches": int(render_batch_count),
        "light_paths": json.loads(json.dumps(light_paths)),
        "lamps": json.loads(json.dumps(lamps)),
    }


_LABELS = (
    ("format", "checkpoint format"),
    ("blender_version", "Blender version"),
    ("scene_hash", "scene (edited or another file)"),
    ("world_from_grid", "volume transform"),
    ("capture_path", "capture path"),
    ("probes_per_render", "probes per render"),
    ("render_batches", "render batch count"),
)


def _with_current_names(manifest):
    """``manifest`` with the names older versions wrote (``render_chunks``, setting ``chunk``) renamed and
    the settings they did not have yet at the value they baked with."""
    manifest = dict(manifest)
    if "render_chunks" in manifest and "render_batches" not in manifest:
        manifest["render_batches"] = manifest.pop("render_chunks")
    settings = manifest.get("settings")
    if isinstance(settings, dict):
        if "chunk" in settings and "part" not in settings:
            settings = {("part" if key == "chunk" else key): value for key, value in settings.items()}
        manifest["settings"] = _SETTINGS_BEFORE_THEY_EXISTED | settings
    return manifest


def manifest_difference(found, expected):
    """The first difference between the checkpoint's manifest ``found`` and this bake's ``expected``,
    as one phrase naming it ('setting samples 8 differs from this bake's 16'); None when they agree.
    Values compare exactly: a bit-identical resume needs exactly the same inputs."""
    if not isinstance(found, dict):
        return "the manifest is not a JSON object"
    found = _with_current_names(found)
    for key, label in _LABELS:
        if found.get(key) != expected[key]:
            if key in ("scene_hash", "world_from_grid"):
                return f"the {label} differs"
            return f"{label} {found.get(key)!r} differs from this bake's {expected[key]!r}"
    for group, label in (("settings", "setting"), ("light_paths", "Cycles light path setting")):
        theirs, ours = found.get(group), expected[group]
        if not isinstance(theirs, dict):
            return f"the manifest has no {group}"
        for key in sorted(set(theirs) | set(ours)):
            if theirs.get(key) != ours.get(key):
                return f"{label} {key} {theirs.get(key)!r} differs from this bake's {ours.get(key)!r}"
    if found.get("lamps") != expected["lamps"]:
        return "the lamps differ"
    unknown = sorted(set(found) - set(expected))
    if unknown:
        return f"the manifest has unknown entries {unknown}"
    return None


def _json_scalar(value):
    """numpy scalars (bool_, int64, float64) as their Python values, exactly."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _canonical(manifest):
    return json.dumps(manifest, sort_keys=True, separators=(",", ":")).encode("utf-8")


def _manifest_file(path):
    """(the manifest at ``path``, None), or (None, why it is unreadable)."""
    try:
        with open(path, "rb") as handle:
            return json.loads(handle.read().decode("utf-8")), None
    except (OSError, ValueError) as error:
        return None, f"its manifest is unreadable ({type(error).__name__})"


def _remove_temporaries(folder):
    """Half-written files of a killed bake (``write_atomic``'s temporaries)."""
    for path in glob.glob(os.path.join(glob.escape(folder), ".*.tmp")):
        try:
            os.remove(path)
        except OSError:
            pass


class Checkpoint:
    """The checkpoint folder ``folder`` of the bake described by ``manifest``.

    ``Checkpoint.open`` starts a new one or (``resume``) takes over a matching one; ``write_batch``
    stores a finished render batch, ``read_batch`` reads one back (None when absent or untrustworthy,
    with the reason in ``rejected``), ``remove`` deletes the folder once the volume is written.
    """

    def __init__(self, folder, manifest):
        self.folder = os.fspath(folder)
        self.manifest = manifest
        self.manifest_digest = hashlib.sha256(_canonical(manifest)).digest()
        self.rejected = []  # (render batch, reason) of batch files refused by read_batch

    @classmethod
    def open(cls, folder, manifest, resume=False, discard_mismatch=False):
        """The checkpoint of this bake in ``folder``. Without ``resume`` any old checkpoint there is
        discarded. With ``resume`` a checkpoint whose manifest differs raises BakeError naming the
        difference (it is left as it was), unless ``discard_mismatch``: then it is discarded. Raises
        BakeError when the folder cannot be made or is not a checkpoint (it is never deleted then)."""
        checkpoint = cls(folder, manifest)
        path = os.path.join(checkpoint.folder, MANIFEST_NAME)
        if os.path.lexists(checkpoint.folder):
            if not os.path.isdir(checkpoint.folder) or not os.path.isfile(path):
                raise BakeError(f"{checkpoint.folder} is in the way of the bake's checkpoint and is not one: "
                                "move or delete it")
            found, difference = _manifest_file(path) if resume else (None, "not resumed")
            difference = difference or manifest_difference(found, manifest)
            if difference is None:
                _remove_temporaries(checkpoint.folder)
                return cls(folder, found)  # its own manifest: an older version's names hash as they were written
            if resume and not discard_mismatch:
                raise BakeError(f"the checkpoint {checkpoint.folder} is not from this bake: {difference}; "
                                "it is kept as it was (bake without resuming, or with --force, to discard it)")
            checkpoint.remove()
        try:
            os.makedirs(checkpoint.folder)
        except OSError as error:
            raise BakeError(f"cannot make the checkpoint folder {checkpoint.folder}: "
                            f"{error.strerror or error}") from None
        try:
            write_atomic(path, json.dumps(manifest, indent=1, sort_keys=True).encode("utf-8"))
        except BaseException:
            checkpoint.remove()  # a full disk leaves no empty folder behind
            raise
        return checkpoint

    def batch_path(self, batch):
        return os.path.join(self.folder, f"{BATCH_FILE_PREFIX}{int(batch):06d}.bin")

    def write_batch(self, batch, arrays, notes):
        """Store render batch ``batch``: ``arrays`` {name: ndarray}, ``notes`` a JSON-ready dict. Atomic."""
        buffer = io.BytesIO()
        members = {name: np.ascontiguousarray(value) for name, value in arrays.items()}
        text = json.dumps(dict(notes, batch=int(batch)), default=_json_scalar)
        members[_NOTES] = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
        np.savez(buffer, **members)
        payload = buffer.getvalue()
        write_atomic(self.batch_path(batch), MAGIC + self.manifest_digest + hashlib.sha256(payload).digest() + payload)

    def read_batch(self, batch, shapes):
        """Render batch ``batch`` as (arrays, notes), or None when it has no file or the file cannot be
        trusted (the reason goes to ``rejected`` and the file is deleted). ``shapes`` {name: (shape, dtype)}
        names every array the file must hold, exactly (an older version's ``lamp_visibility`` of
        (lamps, probes) reads as (lamps, probes, 1))."""
        path = self.batch_path(batch)
        if not os.path.exists(path):
            return None
        try:
            return self._parse(path, batch, shapes)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as error:
            self.rejected.append((int(batch), str(error) or type(error).__name__))
            try:
                os.remove(path)
            except OSError:
                pass
            return None

    def _parse(self, path, batch, shapes):
        with open(path, "rb") as handle:
            data = handle.read()
        header = len(MAGIC) + 2 * _DIGEST_BYTES
        if len(data) < header or data[: len(MAGIC)] != MAGIC:
            raise ValueError("not a checkpoint batch file (truncated or overwritten)")
        if data[len(MAGIC) : len(MAGIC) + _DIGEST_BYTES] != self.manifest_digest:
            raise ValueError("written for another manifest")
        payload = data[header:]
        if hashlib.sha256(payload).digest() != data[header - _DIGEST_BYTES : header]:
            raise ValueError("checksum mismatch (truncated or corrupted)")
        with np.load(io.BytesIO(payload), allow_pickle=False) as archive:
            names = set(archive.files)
            if names != set(shapes) | {_NOTES}:
                raise ValueError(f"holds arrays {sorted(names - {_NOTES})}, expected {sorted(shapes)}")
            arrays = {}
            for name, (shape, dtype) in shapes.items():
                value = archive[name]
                if name == "lamp_visibility" and value.shape + (1,) == tuple(shape):
                    value = value[..., None]  # older versions: (lamps, probes), one node per probe
                if value.shape != tuple(shape) or value.dtype != np.dtype(dtype):
                    raise ValueError(f"array {name} is {value.dtype}{value.shape}, "
                                     f"expected {np.dtype(dtype)}{tuple(shape)}")
                arrays[name] = value
            notes = json.loads(archive[_NOTES].tobytes().decode("utf-8"))
        if not isinstance(notes, dict) or notes.get("batch", notes.get("chunk")) != int(batch):
            raise ValueError("holds another render batch")
        return arrays, notes

    def remove(self):
        """Delete the checkpoint folder (after the volume is written, or to discard it)."""
        shutil.rmtree(self.folder, ignore_errors=True)
