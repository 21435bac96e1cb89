"""Subject workspace: one directory per subject, versioned artifacts and a provenance manifest.

Layout (``ROOT`` is the workspace root, e.g. ``./demo-out``)::

    ROOT/subjects/ID/
        manifest.json            provenance of every artifact (schema ``dammrl.workspace/1``)
        recordings/              pre-experiment recordings (copied in, never edited)
        models/                  identified subject models   (model-v001.json, model-v002.json, ...)
        controllers/             designed controller banks   (controllers-v001.json, ...)
        runs/                    training runs               (run-v001/, ...)
        sessions/                robot session logs          (session-v001.csv, ...)
        reports/                 generated reports           (report-v001/, ...)
        estimates/               Kalman estimates of a recording (estimates-v001.csv, ``workbench filter``)
        evaluations/             evaluations of a run        (evaluation-v001/, ``workbench evaluate``)
        exports/                 exported actors             (actors-v001/, ``workbench export``)

The subject's workspace is created by the first command that writes into it (``--workspace
ROOT --subject ID`` on ``identify``, ``design``, ``train``, ... or ``demo``).

Nothing is ever overwritten: every new artifact gets the next free version number and sits
beside the old ones. An artifact is first written into ``ID/.staging/`` (by whatever writes
it: ``SubjectModel.save``, the trainer, the report renderer) and moved to its final name only
when the writer finished without error; the move refuses to replace an existing name
(``os.link`` for files, ``os.rename`` onto a fresh name for directories), so two writers never
clobber each other and a crash leaves no half-written artifact under a final name.

Each manifest entry records, for one artifact: its path and sha256 checksum, the inputs it
was made from (paths and sha256 checksums, taken when the artifact was committed), the
parameters and seed, the versions of Python and the scientific packages, the command that made
it and the UTC time. The manifest itself is rewritten atomically (temporary file + rename)
under an exclusive file lock.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import os
import platform
import re
import shutil
import uuid
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

from identification.recording import sidecar_path
from submodels.errors import InputError
from submodels.io import jsonable, read_json, require_schema, write_json_atomic
from submodels.locking import lock_directory

MANIFEST_SCHEMA = "dammrl.workspace/1"
#: The artifact kinds, one sub-directory each.
KINDS: tuple[str, ...] = ("recordings", "models", "controllers", "runs", "sessions", "reports", "estimates", "evaluations",
                          "exports")
#: Distributions whose versions every manifest entry records (absent ones are skipped).
TRACKED_PACKAGES: tuple[str, ...] = ("dammrl-workbench", "numpy", "scipy", "casadi", "control", "filterpy",
                                     "torch", "matplotlib", "pettingzoo", "gymnasium", "ray")
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
_STEM_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
_CHUNK = 1 << 20


# ---------------------------------------------------------------------------------------------
# Checksums and environment
# ---------------------------------------------------------------------------------------------
def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(_CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def sha256_path(path: str | Path) -> str:
    """Hex sha256 of a file, or of a directory tree.

    A directory's checksum is the sha256 of its sorted ``relative/path\\0<file sha256>\\n``
    lines, so it changes when any file is added, removed, renamed or edited.
    """
    path = Path(path)
    if path.is_file():
        return sha256_file(path)
    if not path.is_dir():
        raise InputError("no such file or directory", path=path)
    h = hashlib.sha256()
    for p in sorted(q for q in path.rglob("*") if q.is_file()):
        h.update(f"{p.relative_to(path).as_posix()}\0{sha256_file(p)}\n".encode())
    return h.hexdigest()


def package_versions(names: Sequence[str] = TRACKED_PACKAGES) -> dict[str, str]:
    """Versions of Python, the platform and the installed ``names`` (absent packages skipped)."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def utc_now() -> str:
    """Current UTC time, ISO 8601 with seconds (``2025-01-31T12:00:00Z``)."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def check_subject_id(subject: Any, *, column: str = "subject") -> str:
    """``subject`` if it is a valid subject id (letters, digits, ``_``, ``-``, ``.``; at most 64), else InputError."""
    if not isinstance(subject, str) or not _ID_RE.match(subject):
        raise InputError(f"invalid subject id {subject!r}: use letters, digits, '_', '-', '.' "
                         "(at most 64 characters)", column=column)
    return subject


# ---------------------------------------------------------------------------------------------
# Manifest entries
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Artifact:
    """One manifest entry.

    Attributes
    ----------
    path : str
        Path relative to the subject directory (``models/model-v002.json``).
    kind : str
        One of :data:`KINDS`.
    sha256 : str
        Checksum of the artifact (file or directory tree) when it was committed.
    inputs : tuple of dict
        ``{"path": str, "sha256": str}`` for every input (paths relative to the subject
        directory when inside it, else absolute).
    parameters : dict
        The parameters it was made with (JSON types).
    seed : int or None
    versions : dict
        Python, platform and package versions (:func:`package_versions`).
    command : str
        What made it (e.g. ``workbench demo`` or ``identify``).
    created_utc : str
    """

    path: str
    kind: str
    sha256: str
    inputs: tuple[Mapping[str, str], ...] = ()
    parameters: Mapping[str, Any] = field(default_factory=dict)
    seed: int | None = None
    versions: Mapping[str, str] = field(default_factory=dict)
    command: str = ""
    created_utc: str = ""

    @property
    def version(self) -> int:
        """The artifact's version number (``model-v002.json`` -> 2)."""
        m = re.search(r"-v(\d+)", Path(self.path).name)
        return int(m.group(1)) if m else 0

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "kind": self.kind, "sha256": self.sha256,
                "inputs": [dict(i) for i in self.inputs], "parameters": jsonable(self.parameters),
                "seed": self.seed, "versions": dict(self.versions), "command": self.command,
                "created_utc": self.created_utc}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, where: str, index: int) -> "Artifact":
        fld = f"artifacts[{index}]"
        if not isinstance(data, Mapping):
            raise InputError("each artifact must be an object", path=where, column=fld)
        for key in ("path", "kind", "sha256"):
            if not isinstance(data.get(key), str) or not data.get(key):
                raise InputError(f"'{key}' must be a non-empty string", path=where, column=f"{fld}.{key}")
        if data["kind"] not in KINDS:
            raise InputError(f"unknown kind {data['kind']!r} (expected one of {list(KINDS)})", path=where,
                             column=f"{fld}.kind")
        inputs = data.get("inputs", [])
        if not isinstance(inputs, list) or not all(isinstance(i, Mapping) and "path" in i for i in inputs):
            raise InputError("'inputs' must be a list of {path, sha256} objects", path=where,
                             column=f"{fld}.inputs")
        seed = data.get("seed")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise InputError("'seed' must be an integer or null", path=where, column=f"{fld}.seed")
        return cls(path=data["path"], kind=data["kind"], sha256=data["sha256"],
                   inputs=tuple(dict(i) for i in inputs), parameters=dict(data.get("parameters") or {}),
                   seed=seed, versions=dict(data.get("versions") or {}), command=str(data.get("command", "")),
                   created_utc=str(data.get("created_utc", "")))


class StagedArtifact:
    """A reserved staging path for an artifact being written (see :meth:`SubjectWorkspace.new_artifact`).

    Attributes
    ----------
    path : Path
        Where the writer writes (a file, or a directory for ``directory=True``).
    final_path : Path or None
        The committed path, set when the ``with`` block ended without error.
    artifact : Artifact or None
        The manifest entry, set on commit.
    inputs, parameters : list, dict
        May be extended inside the ``with`` block (e.g. with a seed chosen late).
    seed : int or None
    """

    def __init__(self, path: Path, kind: str, stem: str, suffix: str, directory: bool,
                 inputs: list[str | Path], parameters: dict[str, Any], seed: int | None, command: str):
        self.path = path
        self.kind = kind
        self.stem = stem
        self.suffix = suffix
        self.directory = directory
        self.inputs = inputs
        self.parameters = parameters
        self.seed = seed
        self.command = command
        self.final_path: Path | None = None
        self.artifact: Artifact | None = None
        #: suffix -> source file copied beside the artifact under the same versioned stem
        self.companions: dict[str, Path] = {}


# ---------------------------------------------------------------------------------------------
# The workspace
# ---------------------------------------------------------------------------------------------
class SubjectWorkspace:
    """The directory tree and manifest of one subject.

    Parameters
    ----------
    root : str or Path
        Workspace root; the subject lives in ``root/subjects/<subject>``.
    subject : str
        Subject identifier (letters, digits, ``_``, ``-``, ``.``; at most 64 characters).
    create : bool, default True
        Create the directories and an empty manifest when missing; ``False`` requires an
        existing workspace (:class:`InputError` otherwise).

    Examples
    --------
    >>> ws = SubjectWorkspace(tmp, "subject01")                        # doctest: +SKIP
    >>> with ws.new_artifact("models", "model", ".json", inputs=[rec]) as st:   # doctest: +SKIP
    ...     model.save(st.path)
    >>> st.final_path                                                   # doctest: +SKIP
    PosixPath('.../subjects/subject01/models/model-v001.json')
    """

    def __init__(self, root: str | Path, subject: str, *, create: bool = True):
        check_subject_id(subject)
        self.root = Path(root)
        self.subject = subject
        self.dir = self.root / "subjects" / subject
        self.manifest_path = self.dir / "manifest.json"
        if not self.manifest_path.exists():
            if not create:
                raise InputError(
                    "no subject workspace here (manifest.json missing); the first command that writes a subject "
                    f"artefact into it creates it, e.g. 'workbench identify REC.csv --workspace {self.root} "
                    f"--subject {subject}' (see docs/workbench.md)", path=self.manifest_path)
            for kind in KINDS:
                (self.dir / kind).mkdir(parents=True, exist_ok=True)
            with self._locked():
                if not self.manifest_path.exists():
                    self._write_manifest([], created=utc_now())
        else:
            for kind in KINDS:
                (self.dir / kind).mkdir(parents=True, exist_ok=True)
            self._read_manifest()  # validate early

    # -- manifest I/O -------------------------------------------------------------------------
    def writer(self) -> contextlib.AbstractContextManager[Path]:
        """Hold the subject workspace's one-writer lock for a whole command (:func:`writer_lock`)."""
        return writer_lock(self.root, self.subject)

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """The manifest's read-modify-write: a short lock that waits (beside the writer's lock)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        with lock_directory(self.dir, what="workspace manifest", wait=True, name=".manifest.lock"):
            yield

    def _read_manifest(self) -> dict[str, Any]:
        where = str(self.manifest_path)
        data = read_json(self.manifest_path)
        require_schema(data, MANIFEST_SCHEMA, "a workspace manifest", where)
        if data.get("subject") != self.subject:
            raise InputError(f"manifest is for subject {data.get('subject')!r}, not {self.subject!r}",
                             path=where, column="subject")
        arts = data.get("artifacts")
        if not isinstance(arts, list):
            raise InputError("'artifacts' must be a list", path=where, column="artifacts")
        return {"created_utc": data.get("created_utc", ""),
                "artifacts": [Artifact.from_dict(a, where=where, index=i) for i, a in enumerate(arts)]}

    def _write_manifest(self, artifacts: Sequence[Artifact], *, created: str) -> None:
        write_json_atomic(self.manifest_path, {
            "schema": MANIFEST_SCHEMA, "subject": self.subject, "created_utc": created,
            "artifacts": [a.to_dict() for a in artifacts]})

    # -- queries --------------------------------------------------------------------------------
    def kind_dir(self, kind: str) -> Path:
        """The directory of one artifact kind."""
        _check_kind(kind)
        return self.dir / kind

    def artifacts(self, kind: str | None = None) -> list[Artifact]:
        """Manifest entries, oldest first, optionally of one kind."""
        arts = self._read_manifest()["artifacts"]
        return [a for a in arts if kind is None or a.kind == kind]

    def artifact(self, path: str | Path) -> Artifact:
        """The manifest entry of ``path`` (absolute, or relative to the subject directory)."""
        rel = self.relative(path)
        for a in self.artifacts():
            if a.path == rel:
                return a
        raise InputError("not an artifact of this workspace (not in manifest.json)", path=path)

    def latest(self, kind: str, stem: str | None = None, suffix: str | None = None) -> Path | None:
        """Path of the newest artifact of ``kind`` (and ``stem``, and ``suffix``), or None."""
        _check_kind(kind)
        found = [a for a in self.artifacts(kind)
                 if (stem is None or Path(a.path).name.startswith(f"{stem}-v"))
                 and (suffix is None or (Path(a.path).name.endswith(suffix) if suffix
                                         else (self.dir / a.path).is_dir()))]
        return self.dir / found[-1].path if found else None

    def relative(self, path: str | Path) -> str:
        """``path`` relative to the subject directory when inside it, else absolute (POSIX form)."""
        p = Path(path)
        if not p.is_absolute():
            cand = self.dir / p
            p = cand if cand.exists() else p.resolve()
        try:
            return p.resolve().relative_to(self.dir.resolve()).as_posix()
        except ValueError:
            return p.resolve().as_posix()

    def next_version(self, kind: str, stem: str, suffix: str = "") -> int:
        """The next free version number of ``kind/stem-vNNN<suffix>`` (on disk or in the manifest)."""
        _check_kind(kind)
        pat = re.compile(rf"^{re.escape(stem)}-v(\d+){re.escape(suffix)}$")
        used = [int(m.group(1)) for p in self.kind_dir(kind).iterdir() if (m := pat.match(p.name))]
        used += [a.version for a in self.artifacts(kind) if pat.match(Path(a.path).name)]
        return max(used, default=0) + 1

    def verify(self) -> list[str]:
        """Re-checksum every artifact; returns one message per missing or changed artifact."""
        problems = []
        for a in self.artifacts():
            p = self.dir / a.path
            if not p.exists():
                problems.append(f"{a.path}: missing")
            elif sha256_path(p) != a.sha256:
                problems.append(f"{a.path}: checksum changed since it was recorded")
        return problems

    # -- adding artifacts -----------------------------------------------------------------------
    @contextlib.contextmanager
    def new_artifact(self, kind: str, stem: str, suffix: str = "", *, directory: bool = False,
                     inputs: Sequence[str | Path] = (), parameters: Mapping[str, Any] | None = None,
                     seed: int | None = None, command: str = "") -> Iterator[StagedArtifact]:
        """Stage a new artifact; commit it under the next version when the block succeeds.

        Parameters
        ----------
        kind : str
            One of :data:`KINDS`.
        stem : str
            Name stem: the artifact becomes ``kind/<stem>-vNNN<suffix>``.
        suffix : str
            File suffix (``.json``, ``.csv``); ``""`` for directories.
        directory : bool
            The writer writes a directory (created empty for it) instead of a file.
        inputs : sequence of path
            Files or directories it is made from; checksummed at commit time.
        parameters : mapping, optional
            Parameters to record (JSON types; paths become strings).
        seed : int, optional
        command : str
            What made it.

        Yields
        ------
        StagedArtifact
            Write to ``.path``; after the block, ``.final_path`` and ``.artifact`` are set.
            On an exception nothing is committed and the staging path is removed.
        """
        _check_kind(kind)
        if not _STEM_RE.match(stem) or "-v" in stem:
            raise InputError(f"invalid artifact stem {stem!r}", column="stem")
        staging = self.dir / ".staging"
        staging.mkdir(parents=True, exist_ok=True)
        tmp = staging / f"{stem}-{uuid.uuid4().hex[:12]}{suffix}"
        if directory:
            tmp.mkdir()
        staged = StagedArtifact(tmp, kind, stem, suffix, directory, list(inputs), dict(parameters or {}),
                                seed, command)
        try:
            yield staged
            if not tmp.exists():
                raise InputError("the writer produced nothing", path=tmp)
            self._commit(staged)
        finally:
            if tmp.exists():
                if tmp.is_dir():
                    shutil.rmtree(tmp, ignore_errors=True)
                else:
                    tmp.unlink()

    def _commit(self, st: StagedArtifact) -> None:
        digest = sha256_path(st.path)
        inputs = []
        for p in st.inputs:
            p = Path(p)
            if not p.exists():
                raise InputError("input of an artifact does not exist", path=p)
            inputs.append({"path": self.relative(p), "sha256": sha256_path(p)})
        versions = package_versions()
        with self._locked():
            state = self._read_manifest()
            arts = state["artifacts"]
            n = self.next_version(st.kind, st.stem, st.suffix)
            while True:
                final = self.kind_dir(st.kind) / f"{st.stem}-v{n:03d}{st.suffix}"
                side_finals = {sfx: final.with_name(f"{st.stem}-v{n:03d}{sfx}") for sfx in st.companions}
                if any(p.exists() for p in side_finals.values()):
                    n += 1  # a stray file holds this version's companion name: skip the version
                    continue
                try:
                    _move_no_replace(st.path, final, st.directory)
                    break
                except FileExistsError:
                    n += 1  # the name is taken (by a file outside the manifest): next version
            new = [Artifact(path=final.relative_to(self.dir).as_posix(), kind=st.kind, sha256=digest,
                            inputs=tuple(inputs), parameters=jsonable(st.parameters), seed=st.seed,
                            versions=versions, command=st.command, created_utc=utc_now())]
            for sfx, src in st.companions.items():
                tmp = st.path.with_name(st.path.name + sfx)
                shutil.copyfile(src, tmp)
                _move_no_replace(tmp, side_finals[sfx], False)
                new.append(Artifact(path=side_finals[sfx].relative_to(self.dir).as_posix(), kind=st.kind,
                                    sha256=sha256_file(side_finals[sfx]),
                                    inputs=({"path": self.relative(src), "sha256": sha256_file(src)},),
                                    parameters={"sidecar_of": new[0].path}, versions=versions,
                                    command=st.command, created_utc=utc_now()))
            self._write_manifest(arts + new, created=state["created_utc"])
            art = new[0]
        st.final_path = final
        st.artifact = art

    def add_file(self, source: str | Path, kind: str, stem: str | None = None, *,
                 parameters: Mapping[str, Any] | None = None, seed: int | None = None,
                 command: str = "import", sidecars: Mapping[str, str | Path] | None = None) -> Path:
        """Copy an existing file in as a new version; returns its path in the workspace.

        The source itself is recorded as the input. ``sidecars`` maps a suffix to a file copied
        along under the same versioned name (``{".json": "rec.json"}`` puts
        ``recording-v003.json`` beside ``recording-v003.csv``); each gets its own manifest entry.
        """
        source = Path(source)
        if not source.is_file():
            raise InputError("file not found", path=source)
        name = source.name
        suffix = ".csv.gz" if name.endswith(".csv.gz") else source.suffix
        stem = stem or _clean_stem(name[: len(name) - len(suffix)] if suffix else name)
        sides = {sfx: Path(p) for sfx, p in (sidecars or {}).items()}
        for p in sides.values():
            if not p.is_file():
                raise InputError("sidecar file not found", path=p)
        with self.new_artifact(kind, stem, suffix, inputs=[source], parameters=parameters, seed=seed,
                               command=command) as st:
            shutil.copyfile(source, st.path)
            st.companions.update(sides)
        assert st.final_path is not None
        return st.final_path


# ---------------------------------------------------------------------------------------------
# Artefacts the commands and the pipeline commit (torch-free: the core install uses them)
# ---------------------------------------------------------------------------------------------
def writer_lock(root: str | Path, subject: str) -> contextlib.AbstractContextManager[Path]:
    """The one-writer lock of subject ``subject``'s workspace under ``root`` (re-entrant in a thread).

    Created with the subject's directory when missing (the command is about to write into it).
    """
    check_subject_id(subject)
    return lock_directory(Path(root) / "subjects" / subject, what="subject workspace")


def import_recordings(ws: SubjectWorkspace, paths: Sequence[str | Path], *, command: str = "import") -> list[Path]:
    """Copy recordings into ``recordings/`` (with their sidecars); an identical file already there is reused."""

    out = []
    known = {a.sha256: ws.dir / a.path for a in ws.artifacts("recordings")}
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise InputError("recording not found", path=p)
        digest = sha256_file(p)
        if digest in known:
            out.append(known[digest])
            continue
        side = sidecar_path(p)
        stem = "rec"
        out.append(ws.add_file(p, "recordings", stem, command=command, parameters={"source": str(p)},
                               sidecars={".json": side} if side.is_file() else None))
    return out


def commit_model(ws: SubjectWorkspace, result: Any, inputs: Sequence[str | Path], *,
                 parameters: Mapping[str, Any] | None = None, command: str = "identify",
                 plot_format: str | None = "png", dpi: float = 90) -> Path:
    """Commit an identification result as ``models/model-vNNN.json`` with its fit plot beside it.

    Parameters
    ----------
    result : identification.subject_fit.IdentificationResult
        What :func:`identification.subject_fit.identify` returned (``save`` and ``figure``).
    inputs : sequence of path
        The recordings it was identified from (recorded in the manifest).
    plot_format : str or None
        ``png``, ``pdf`` or ``svg``: the plot ``model-vNNN.<format>`` (the reports embed a
        ``.png``); None for no plot.
    dpi : float
        Resolution of the plot [dots per inch].
    """
    return commit_with_plot(ws, "models", "model", result.save, result.figure, inputs=inputs, parameters=parameters,
                            command=command, plot_format=plot_format, dpi=dpi)


def commit_with_plot(ws: SubjectWorkspace, kind: str, stem: str, save: Callable[[Path], Any],
                     figure: Callable[[], Any] | None, *, inputs: Sequence[str | Path] = (),
                     parameters: Mapping[str, Any] | None = None, seed: int | None = None, command: str = "",
                     plot_format: str | None = "png", dpi: float = 90) -> Path:
    """Commit a JSON artefact ``kind/<stem>-vNNN.json`` written by ``save(path)``, its plot beside it.

    ``figure()`` returns the matplotlib figure, saved as ``<stem>-vNNN.<plot_format>`` (no plot
    when ``figure`` or ``plot_format`` is None). Both files are committed together or not at all.
    """
    fig_path = None
    with ws.new_artifact(kind, stem, ".json", inputs=list(inputs), command=command, seed=seed,
                         parameters=dict(parameters or {})) as st:
        save(st.path)
        if figure is not None and plot_format is not None:
            fig_path = st.path.with_suffix("." + plot_format)
            try:
                figure().savefig(fig_path, format=plot_format, dpi=dpi)
                st.companions["." + plot_format] = fig_path
            except BaseException:
                fig_path.unlink(missing_ok=True)
                raise
    if fig_path is not None:
        fig_path.unlink(missing_ok=True)
    assert st.final_path is not None
    return st.final_path


def _clean_stem(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_.]+", "_", name).strip("._") or "file"
    return s[:60]


def _move_no_replace(src: Path, dst: Path, directory: bool) -> None:
    """Move ``src`` to ``dst``, raising FileExistsError rather than replacing anything."""
    if directory:
        if dst.exists():
            raise FileExistsError(dst)
        dst.mkdir()  # exclusive: raises FileExistsError if someone else made it
        try:
            os.rename(src, dst)  # onto an empty directory we own
        except OSError:
            dst.rmdir()
            raise
    else:
        os.link(src, dst)  # raises FileExistsError; never replaces
        os.unlink(src)


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise InputError(f"unknown artifact kind {kind!r} (expected one of {list(KINDS)})", column="kind")


__all__ = ["MANIFEST_SCHEMA", "KINDS", "Artifact", "StagedArtifact", "SubjectWorkspace", "check_subject_id", "writer_lock",
           "import_recordings", "commit_model", "commit_with_plot", "sha256_file", "sha256_path", "package_versions", "utc_now"]
