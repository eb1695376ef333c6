"""``python -m mavsign``: create MAVLink signing key files.

    python -m mavsign create PATH [--format hex|binary] [--force]
    python -m mavsign create-dir DIR --sysids 1 2 3 [--format hex|binary] [--force]
    python -m mavsign check PATH
    python -m mavsign provision --url CONNECTION --sysid N PATH   (SETUP_SIGNING over a trusted link)

Exit codes: 0 done, 1 provisioned but not confirmed, 2 usage error or an unusable/existing file (the message says the fix).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mavsign.keys import KeyFileError, key_path_for, read_key, write_key


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mavsign", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("create", help="write one new random key file (mode 0600)")
    c.add_argument("path", type=Path)
    d = sub.add_parser("create-dir", help="write DIR/<sysid>.key for each sysid (mode 0600, DIR 0700)")
    d.add_argument("dir", type=Path)
    d.add_argument("--sysids", type=int, nargs="+", required=True)
    for p in (c, d):
        p.add_argument("--format", choices=["hex", "binary"], default="hex")
        p.add_argument("--force", action="store_true", help="overwrite existing files")
    k = sub.add_parser("check", help="validate a key file (exists, 32 bytes, owner-only permissions)")
    k.add_argument("path", type=Path)
    pv = sub.add_parser("provision", help="send the key to an autopilot with SETUP_SIGNING (over USB, not radio)")
    pv.add_argument("path", type=Path)
    pv.add_argument("--url", required=True, help="pymavlink connection: /dev/ttyACM0, udpout:HOST:PORT, ...")
    pv.add_argument("--sysid", type=int, required=True)
    pv.add_argument("--timeout", type=float, default=10.0)
    args = ap.parse_args(argv)
    try:
        if args.cmd == "provision":
            from mavsign.provision import provision
            ok = provision(args.url, args.sysid, read_key(args.path), args.timeout)
            print(f"sysid {args.sysid}: " + ("signs with the key" if ok else
                  "sent, but no signed HEARTBEAT came back (turn signing on in the autopilot, then check again)"))
            return 0 if ok else 1
        if args.cmd == "check":
            read_key(args.path)
            print(f"{args.path}: ok")
            return 0
        if args.cmd == "create":
            paths = [args.path]
        else:
            if any(not 1 <= s <= 255 for s in args.sysids):
                print("mavsign: error: --sysids: system ids are 1..255", file=sys.stderr)
                return 2
            args.dir.mkdir(mode=0o700, parents=True, exist_ok=True)
            paths = [key_path_for(args.dir, s) for s in args.sysids]
        for p in paths:
            write_key(p, fmt=args.format, overwrite=args.force)
            print(f"wrote {p}")
    except FileExistsError as exc:
        print(f"mavsign: error: {exc.filename} exists; fix: pass --force to replace it (the vehicle "
              f"must then get the new key too)", file=sys.stderr)
        return 2
    except KeyFileError as exc:
        print(f"mavsign: error: {exc}", file=sys.stderr)
        return 2
    except (OSError, TimeoutError) as exc:
        print(f"mavsign: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
