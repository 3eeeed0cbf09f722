"""What the commands that read or write packs share: ``--data`` locations (folders or URLs)
and ``--storage-option KEY=VALUE``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from msapr.config.errors import MsaprError
from msapr.config.structured import parse_value

STORAGE_OPTION_HELP = ("An option of the file system of URLs (s3://, gs://, az://, https://), "
                       "KEY=VALUE, e.g. endpoint_url=http://minio:9000 or anon=true; dotted "
                       "keys nest (client_kwargs.region_name=eu-west-1). Repeatable. "
                       "Credentials come from the protocol's environment variables and "
                       "config files.")


def storage_option() -> Any:
    return typer.Option([], "--storage-option", metavar="KEY=VALUE", help=STORAGE_OPTION_HELP)


def parse_storage_options(items: list[str]) -> dict[str, Any]:
    """``["endpoint_url=http://h:9000", "client_kwargs.region_name=eu"]`` -> nested dict."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        parts = [p for p in key.strip().split(".") if p]
        if not sep or not parts:
            raise MsaprError(f"--storage-option {item!r}: write KEY=VALUE, e.g. "
                             "endpoint_url=http://localhost:9000")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise MsaprError(f"--storage-option {item!r}: {p} is set twice")
        node[parts[-1]] = parse_value(text)
    return out


def check_data(data: list[str]) -> None:
    """Local ``--data`` folders must exist (URLs are checked when read)."""
    from msapr.storage.remote import is_url

    for d in data:
        if not is_url(d) and not Path(d.removeprefix("file://")).is_dir():
            raise MsaprError(f"--data {d}: no such directory; pass a pack made by msapr pack "
                             "(a folder, or a URL such as s3://bucket/pack)")
