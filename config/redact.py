"""Which settings are credentials, and the redacted form every file a run writes holds.

A run keeps its settings in memory as given; ``config.json``, checkpoints, trackers' params
and exports store :func:`redact` of them: every key name kept, the value of a credential
replaced by :data:`REDACTED`. A credential is a key whose name says so (:func:`is_secret_name`)
at any depth, any value under ``headers`` (an HTTP header may carry any token), or a URL
holding a password (``scheme://user:password@host``, such as a tracking server's or a
database's URI: :func:`holds_password`). A redacted
value read back is never sent: :func:`redacted_keys` finds them so the file system's caller
can ask for the real one (:func:`check_not_redacted`).
"""

from __future__ import annotations

import re
from typing import Any

from msapr.config.errors import MsaprError

REDACTED = "<redacted>"

# Names of credentials: s3fs key/secret/token (and botocore's aws_secret_access_key,
# aws_session_token), adlfs account_key/sas_token/connection_string/client_secret, gcsfs
# token, passwords, HTTP authorization and cookies. A name ending in "_key" is a key (an
# account, customer or private key); "_key_id" names such as sse_kms_key_id are identifiers
# a reader needs and no secret, so they are kept, except an access key id, half of a pair.
_SECRET = re.compile(r"(^|_)key$|secret|token|passw|authori[sz]ation|credential|"
                     r"connection_string|cookie|access_key|api_?key", re.IGNORECASE)
_ALL_SECRET = re.compile(r"headers", re.IGNORECASE)  # every value under it
# A URL whose user part carries a password.
_PASSWORD_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://[^/?#@\s]*:[^/?#@\s]*@")


def is_secret_name(name: str) -> bool:
    """Whether a setting named ``name`` (one key, any depth) holds a credential."""
    return bool(_SECRET.search(str(name)))


def holds_password(value: Any) -> bool:
    """Whether ``value`` is a URL with a password in it (``https://user:pw@host/...``)."""
    return isinstance(value, str) and bool(_PASSWORD_URL.match(value))


def redact(value: Any, *, secret: bool = False) -> Any:
    """A copy of ``value`` (plain data: dicts, lists, scalars) with every credential's value
    replaced by :data:`REDACTED`; keys are kept, so the redacted form shows what was set."""
    if isinstance(value, dict):
        return {k: redact(v, secret=secret or is_secret_name(k) or bool(_ALL_SECRET.fullmatch(
            str(k)))) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [redact(v, secret=secret) for v in value]
    return REDACTED if (secret or holds_password(value)) and value is not None else value


def redacted_keys(value: Any, prefix: str = "") -> list[str]:
    """The dotted keys in ``value`` whose value is :data:`REDACTED`."""
    if isinstance(value, dict):
        return [k for key, v in value.items()
                for k in redacted_keys(v, f"{prefix}.{key}" if prefix else str(key))]
    if isinstance(value, (list, tuple)):
        return [k for i, v in enumerate(value) for k in redacted_keys(v, f"{prefix}[{i}]")]
    return [prefix] if value == REDACTED else []


def check_not_redacted(options: dict, where: str) -> None:
    """An error naming each credential in ``options`` that is only the redacted form a
    saved run holds: it was never saved, so it must be given again."""
    keys = redacted_keys(options)
    if keys:
        names = ", ".join(f"{where}.{k}" for k in keys)
        raise MsaprError(
            f"{names} is {REDACTED!r}: a saved run keeps no credentials, so give it again "
            f"(--storage-option KEY=VALUE, or msapr train's --set '{where}={{...}}'), or let "
            "the protocol read it from its environment variables or config files")
