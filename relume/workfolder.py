"""The work folder of ``relume upsample``: finished stages kept beside the output, resume.

The work folder ``.OUT.relume-work`` records the hash of the inputs (:func:`field_hash`), the
hash of the configuration (:func:`config_hash`: all of it but its ``execution`` section, which
never changes a byte) and :data:`METHOD_VERSION`; a resumed run reuses the finished stages and
the synthesised images already written, and refuses when any of them differs, so a resumed
field never mixes the results of two versions or two configurations.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass, field as dataclass_field
from pathlib import Path

import numpy as np

from relume.config import Config
from relume.errors import CaptureError
from relume.field import ReflectanceField
from relume.outputs import remove_path, work_folder, writing

__all__ = ["METHOD_VERSION", "WorkFolder", "config_hash", "field_hash", "file_hashes"]

#: Version of the method's results and of the work folder's layout. Bump it whenever a change
#: of the code changes a result byte for the same inputs and configuration (or the work
#: folder's files), so that ``--resume`` refuses a work folder of the old code.
#: 2: counter-based random numbers (issue 10), the configuration in sections.
#: 3: the superres images mixed with model-guided interpolation and RBF (issue 13).
#: 4: level-set blends stop once their meeting image has settled (``level_sets.settle_steps``,
#: issue 14): a configuration written before reads with the new default.
#: 5: the SH fit's 4x4 solves as ``L D L^T`` and its residuals on luminance first (the last bits
#: of extrapolated pixels, issue 14).
METHOD_VERSION = 5


def field_hash(field: ReflectanceField) -> str:
    """SHA-256 of what the method sees of a capture: the decoded images and the directions."""
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(field.directions, dtype=np.float64).tobytes())
    for image in field.images:
        digest.update(np.ascontiguousarray(image, dtype=np.float32).tobytes())
    return digest.hexdigest()


def file_hashes(field: ReflectanceField) -> dict[str, str]:
    """SHA-256 of the capture's source files (light file and images), where they exist (or
    those recorded in ``field.metadata["file_hashes"]``, as a model records them)."""
    if "file_hashes" in field.metadata:
        return dict(field.metadata["file_hashes"])
    source = field.metadata.get("source")
    if not source:
        return {}
    source = Path(source)
    folder = source.parent if source.is_file() else source
    out = {}
    for name in ([source.name] if source.is_file() else []) + list(field.names):
        path = folder / name
        if path.is_file():
            out[name] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def config_hash(config: Config) -> str:
    """SHA-256 of every setting that changes the output: the whole configuration but its
    ``execution`` section (the backend, worker count and start method never change a byte),
    and :data:`METHOD_VERSION`."""
    settings = {"method_version": METHOD_VERSION, "config": config.method_dict()}
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()


@dataclass
class WorkFolder:
    """The folder beside the output where finished stages are kept until the run completes."""

    path: Path
    state: dict = dataclass_field(default_factory=dict)

    @classmethod
    def for_output(cls, output: Path) -> "WorkFolder":
        return cls(work_folder(output))

    @property
    def temp(self) -> Path:
        """Where files are written before they are renamed into ``capture/`` (never swept into
        the result: a killed run's partial files stay here and are removed on resume)."""
        return self.path / "tmp"

    def open(self, inputs: str, settings: str, resume: bool) -> None:
        """Start fresh, or (``resume``) continue a run of the same inputs and settings by the
        same :data:`METHOD_VERSION`; anything else is a CaptureError naming the work folder."""
        state_file = self.path / "state.json"
        if resume and state_file.is_file():
            state = self._read_state(state_file)
            if state.get("method_version") != METHOD_VERSION:
                raise CaptureError(
                    f"cannot resume: the interrupted run was made by relume method version "
                    f"{state.get('method_version', 'before 2')}, this is version "
                    f"{METHOD_VERSION}, whose results differ", self.path,
                    fix="rerun without --resume to start over (the work folder is replaced)")
            if state.get("inputs") != inputs:
                raise CaptureError("cannot resume: the input capture changed since the interrupted "
                                   "run", self.path, fix="rerun without --resume to start over")
            if state.get("settings") != settings:
                raise CaptureError("cannot resume: the configuration changed since the interrupted "
                                   "run", self.path, fix="rerun without --resume, or with the "
                                                         "configuration of the first run")
            self.state = state
            self._remove_partial_files()
            return
        with writing(self.path):
            if self.path.exists():
                shutil.rmtree(self.path)
            (self.path / "capture").mkdir(parents=True)
        self.state = {"method_version": METHOD_VERSION, "inputs": inputs, "settings": settings,
                      "done": []}
        self.save()

    def _remove_partial_files(self) -> None:
        """Drop what a killed run was writing: its temporary files (and, from older versions,
        temporary files inside ``capture/``, whose names start with a dot)."""
        remove_path(self.temp)
        capture = self.path / "capture"
        if capture.is_dir():
            for entry in capture.iterdir():
                if entry.name.startswith("."):
                    remove_path(entry)

    def _read_state(self, state_file: Path) -> dict:
        """The state of an interrupted run, or a CaptureError when it cannot be read."""
        try:
            state = json.loads(state_file.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise CaptureError(f"cannot resume: the state of the interrupted run cannot be read "
                               f"({error})", state_file,
                               fix="rerun without --resume to start over") from None
        if not isinstance(state, dict) or not isinstance(state.get("done"), list):
            raise CaptureError("cannot resume: the state of the interrupted run is not a relume "
                               "work-folder state", state_file,
                               fix="rerun without --resume to start over")
        return state

    def save(self) -> None:
        from relume.imageio import atomic_path

        with atomic_path(self.path / "state.json") as tmp:
            tmp.write_text(json.dumps(self.state, indent=2, sort_keys=True))

    def done(self, stage: str) -> bool:
        return stage in self.state["done"]

    def finish(self, stage: str) -> None:
        self.state["done"].append(stage)
        self.save()
