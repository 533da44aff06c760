"""What a trace says about how it was made: the software, the commit, the cell and the hash of every file it uses."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from protocol.messages import ENCODING, SCHEMA_VERSION
from services.common.urdf import mesh_files


def software_version() -> str:
    """The installed cellguard version, or the source tree's when it runs uninstalled."""
    import importlib.metadata as md

    try:
        return md.version("cellguard")
    except md.PackageNotFoundError:
        pass
    try:
        import tomllib

        data = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())
        return str(data["project"]["version"]) + "+source"
    except (OSError, KeyError, ValueError):
        return "unknown"


def git_commit() -> str | None:
    """The commit of the checkout these sources come from, read from .git without running git."""
    root = Path(__file__).resolve().parents[2] / ".git"
    try:
        head = (root / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        p = root / ref
        if p.is_file():
            return p.read_text().strip()
        for line in (root / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split()[0]
    except OSError:
        pass
    return None


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cell_files(cell) -> dict[str, str]:
    """Every file the cell uses (URDFs, the meshes of the geometry each robot uses, tool and obstacle meshes) -> sha256 hex.

    A file that cannot be read is listed with the reason instead of a hash, so the trace says it.
    """
    paths: list[str] = []
    for r in cell.robots:
        paths.append(r.urdf)
        try:
            paths += mesh_files(r.urdf, r.geometry)
        except (OSError, ValueError, SyntaxError) as exc:  # lxml's parse errors are SyntaxErrors
            paths.append(f"{r.urdf} (meshes unreadable: {exc})")
        if r.tool is not None:
            paths.append(r.tool.mesh)
    for o in cell.obstacles:
        if o.mesh:
            paths.append(o.mesh)
    out: dict[str, str] = {}
    for p in paths:
        if p in out:
            continue
        try:
            out[p] = sha256_file(p)
        except OSError as exc:
            out[p] = f"unreadable: {exc.strerror or exc}"
    return out


@dataclass(frozen=True)
class Provenance:
    """What a trace says about how it was made; written as metadata and the cell file as an attachment."""

    cell_name: str
    cell_file: str
    cell_text: str
    files: dict[str, str]
    version: str
    command: str
    host: str
    started_ns: int
    commit: str | None = None
    bundle: bytes = b""  # the cell with its non-package files (services.common.cellshare), so a trace replays alone

    @property
    def attachment_name(self) -> str:
        return os.path.basename(self.cell_file) or f"{self.cell_name}.yaml"

    def metadata(self) -> dict[str, str]:
        m = {
            "cell": self.cell_name,
            "cell_file": self.cell_file,
            "cell_attachment": self.attachment_name,
            "cell_sha256": hashlib.sha256(self.cell_text.encode()).hexdigest(),
            "version": self.version,
            "command": self.command,
            "host": self.host,
            "started_ns": str(self.started_ns),
            "schema_version": str(SCHEMA_VERSION),
            "message_encoding": ENCODING,
        }
        if self.commit:
            m["git_commit"] = self.commit
        return m


def _bundle(cell) -> bytes:
    from services.common.cellshare import bundle

    try:
        return bundle(cell)
    except OSError:
        return b""


def make_provenance(cell, argv: Iterable[str], host: str, started_ns: int) -> Provenance:
    """The provenance of a recording of ``cell`` by the command ``argv`` on ``host``, started at ``started_ns``."""
    import shlex

    return Provenance(
        cell_name=cell.name,
        cell_file=str(cell.path),
        cell_text=cell.source,
        files=cell_files(cell),
        version=software_version(),
        command=shlex.join(list(argv)),
        host=host,
        started_ns=started_ns,
        commit=git_commit(),
        bundle=_bundle(cell),
    )
