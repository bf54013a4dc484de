"""``encbilat token``: create, list or revoke API tokens in the server's database.

Example::

    $ encbilat token create --role operator --name alice --db encbilat.db
    ebt_...              (shown once; only its SHA-256 is stored)
    $ encbilat token list
    $ encbilat token revoke 3

Works while the server runs (SQLite WAL; the server sees new tokens immediately).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from server import auth, crud
from server.settings import Settings
from server.storage import Storage

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``encbilat token``."""
    p = argparse.ArgumentParser(prog="encbilat token",
                                description="Manage the lab server's API tokens.")
    sub = p.add_subparsers(dest="action", required=True)

    def db_arg(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--db", type=Path, default=None,
                        help="SQLite file (default: the server setting, ./encbilat.db)")

    c = sub.add_parser("create", help="create a token and print it once")
    c.add_argument("--role", required=True, choices=("viewer", "operator", "admin"))
    c.add_argument("--name", default="cli", help="a label for the token")
    c.add_argument("--json", action="store_true", help="print id, role and token as JSON")
    db_arg(c)
    ls = sub.add_parser("list", help="list tokens (never their hashes)")
    ls.add_argument("--json", action="store_true")
    db_arg(ls)
    r = sub.add_parser("revoke", help="revoke a token by id")
    r.add_argument("id", type=int)
    db_arg(r)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``encbilat token``; returns the exit code."""

    args = build_parser().parse_args(argv)
    path = args.db if args.db is not None else Settings().db_path
    with Storage(path, batch_interval_s=0.01) as st:
        if args.action == "create":
            def tx(db: object) -> tuple[int, str]:
                tid, tok = auth.create_token(db, role=args.role, name=args.name,  # type: ignore[arg-type]
                                             created_by="cli")
                crud.audit(db, actor="cli", action="token.create", target=str(tid),  # type: ignore[arg-type]
                           detail={"role": args.role, "name": args.name})
                return tid, tok
            tid, token = st.write(tx)
            if args.json:
                print(json.dumps({"id": tid, "role": args.role, "name": args.name,
                                  "token": token}))
            else:
                print(token)
            return 0
        if args.action == "list":
            with st.reader() as db:
                rows = auth.list_tokens(db)
            if args.json:
                print(json.dumps(rows))
            else:
                for r in rows:
                    state = f"revoked {r['revoked']}" if r["revoked"] else "active"
                    print(f"{r['id']:4d}  {r['role']:8s}  {r['name']:20s}  {r['created']}  "
                          f"{state}")
            return 0
        ok = st.write(lambda db: auth.revoke_token(db, args.id))
        if not ok:
            print(f"encbilat token: no active token with id {args.id}")
            return 1
        st.write(lambda db: crud.audit(db, actor="cli", action="token.revoke",
                                       target=str(args.id)))
        print(f"revoked token {args.id}")
        return 0
