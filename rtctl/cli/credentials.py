"""`rtctl credentials`: write a fresh credentials file (random passwords, mode 0600) or show the ACL."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="override file over the shipped config")
    parser.add_argument("--out", help="file to write (default: [bus.access] credentials_file)")
    parser.add_argument("--force", action="store_true", help="replace an existing file")
    parser.add_argument(
        "--show-acl", action="store_true", help="print the Zenoh ACL generated for the service"
    )


def run(args: argparse.Namespace) -> int:
    from rtctl.config import ConfigError, load_config
    from rtctl.protocol.bus import AccessError, Keys
    from safety.access import acl_config, describe_acl, generate_credentials, load_credentials

    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(exc)
        return 2
    path = args.out or cfg.bus.access.credentials_file
    try:
        if args.show_acl:
            creds = load_credentials(path)
            print(describe_acl(acl_config(Keys(cfg.bus.key_prefix), cfg.bus.access, creds)))
            return 0
        written = generate_credentials(path, force=args.force)
    except AccessError as exc:
        print(exc)
        return 1
    print(
        f"wrote {written} (mode 0600): users operator, safety, service; copy it to each node, never commit it"
    )
    return 0
