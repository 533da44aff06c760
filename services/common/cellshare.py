"""Cells over the network: a bundle (YAML text plus the non-package files it names) served on the `cell` queryable."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import tempfile
from pathlib import Path

from services.common.cell import Cell, CellError, parse_cell
from services.common.urdf import is_package
from protocol.keys import cell_description

BUNDLE_VERSION = 1


def bundled_files(cell: Cell) -> dict[str, str]:
    """Files a bundle carries: those the cell names that do not come from an installed package, {path as written in the
    YAML: absolute path}."""
    import yaml

    doc = yaml.safe_load(cell.source)
    base = Path(cell.path).parent
    out = {}

    def visit(v):
        if isinstance(v, dict):
            for k, x in v.items():
                if k in ("mesh", "urdf") and isinstance(x, str) and not is_package(x):
                    p = Path(x) if os.path.isabs(x) else base / x
                    out[x] = str(p.resolve())
                else:
                    visit(x)
        elif isinstance(v, list):
            for x in v:
                visit(x)

    visit(doc)
    return out


def bundle(cell: Cell) -> bytes:
    files = {}
    for written, path in bundled_files(cell).items():
        data = Path(path).read_bytes()
        files[written] = {"sha256": hashlib.sha256(data).hexdigest(), "data": base64.b64encode(data).decode()}
    return json.dumps({"bundle_version": BUNDLE_VERSION, "cell": cell.name, "path": cell.path, "yaml": cell.source, "files": files}).encode()


def unbundle(payload: bytes, cache_dir: str | None = None) -> Cell:
    """A Cell from a bundle; its files are written under a cache folder named by their content."""
    try:
        d = json.loads(payload)
        if d.get("bundle_version") != BUNDLE_VERSION:
            raise ValueError(f"unknown bundle_version {d.get('bundle_version')!r}")
        text, files = d["yaml"], d["files"]
    except (ValueError, KeyError, TypeError) as exc:
        raise CellError(f"cell from the network: not a cell bundle ({exc})") from None
    digest = hashlib.sha256(payload).hexdigest()[:16]
    root = Path(cache_dir or os.environ.get("CELLGUARD_CACHE", Path(tempfile.gettempdir()) / "cellguard-cells")) / digest
    for written, f in files.items():
        if os.path.isabs(written) or ".." in Path(written).parts:
            # an absolute or escaping path is kept inside the cache under its own name
            target = root / "abs" / Path(written).name
            text = text.replace(written, str(target))
        else:
            target = root / written
        data = base64.b64decode(f["data"])
        if hashlib.sha256(data).hexdigest() != f["sha256"]:
            raise CellError(f"cell from the network: file {written} does not match its hash")
        target.parent.mkdir(parents=True, exist_ok=True)
        if not target.exists():
            target.write_bytes(data)
    return parse_cell(text, f"<network {d['cell']}: {d.get('path', '')}>", root)


def serve(session, cell: Cell):
    """Declare the `cellguard/<cell>/cell` queryable answering with the cell bundle."""
    payload = bundle(cell)
    key = cell_description(cell.name)

    def on_query(query):
        query.reply(key, payload)

    return session.declare_queryable(key, on_query)


FETCH_TIMEOUT_S = 20.0  # a service started with the router (containers, a launcher) waits this long for the cell
ASK_S = 1.0  # each question's own wait


def fetch(session, cell_name: str, timeout_s: float = FETCH_TIMEOUT_S) -> Cell:
    """Get a cell bundle from whoever serves it, asking again every ASK_S until ``timeout_s``: a service that starts
    before the router serves the cell waits for it. CellError when nobody answers in time."""
    import sys
    import time

    key = cell_description(cell_name)
    end = time.monotonic() + timeout_s
    said = False
    while True:
        t0 = time.monotonic()
        for reply in session.get(key, timeout=max(min(ASK_S, end - t0), 0.01)):
            if reply.ok is not None:
                return unbundle(reply.ok.payload.to_bytes())
        now = time.monotonic()
        if now >= end:
            break
        if not said:
            print(f"waiting for the cell on {key} (up to {timeout_s:g} s)", file=sys.stderr, flush=True)
            said = True
        time.sleep(max(min(ASK_S - (now - t0), end - now), 0.0))  # no answer at once (no route yet): ask again in a while
    raise CellError(f"no answer on {key} within {timeout_s:g} s: is `cellguard run` (or `cellguard router --cell FILE`) running and reachable?")


def service_cell(args) -> tuple[Cell, object | None]:
    """The cell a service runs: read from ``args.cell``, or with ``--cell-from-network`` fetched over a session it
    opens from ``args`` (returned for the service to go on with; None otherwise). A CellError names the problem;
    the session is closed then."""
    if not getattr(args, "cell_from_network", False):
        from services.common.cell import load_cell

        return load_cell(args.cell), None
    from services.common.zenoh_io import open_session

    session = open_session(args)
    try:
        return fetch(session, args.cell), session
    except CellError:
        session.close()
        raise
