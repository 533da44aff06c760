"""`cellguard router`: a Zenoh router for the services of a cell to meet at (tests, single-host runs)."""

from __future__ import annotations

import json

from services.common.zenoh_io import DEFAULT_ENDPOINT, add_zenoh_arguments, make_config


def add_arguments(p) -> None:
    p.add_argument("--cell", metavar="CELL", help="also serve this cell file on cellguard/<cell>/cell (for --cell-from-network)")
    add_zenoh_arguments(p)


def run(args) -> int:
    import zenoh

    cell = None
    if args.cell:
        from services.common.cell import CellError, load_cell

        try:
            cell = load_cell(args.cell)
        except CellError as exc:
            print(f"error: {exc}", flush=True)
            return 2
    conf = make_config(args.config, args.connect, args.listen, "router")
    # a config file's own endpoints stand unless --listen replaces them (deploy/zenoh/tls-router.json5 listens on tls/)
    listen = args.listen
    if not listen and args.config:
        given = json.loads(conf.get_json("listen/endpoints"))
        listen = given if isinstance(given, list) else None
    if not listen:
        listen = [DEFAULT_ENDPOINT]
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        print(f"error: cannot start router on {', '.join(listen)}: {exc}", flush=True)
        return 1
    queryable = None
    if cell is not None:
        from services.common.cellshare import serve

        queryable = serve(session, cell)
    print(f"router listening on {', '.join(listen)}" + (f", serving cell {cell.name}" if cell else ""), flush=True)
    from services.common.zenoh_io import shutdown_watchdog, stop_flag

    stop_flag().wait()

    with shutdown_watchdog("router"):
        if queryable is not None:
            queryable.undeclare()
        session.close()
    return 0
