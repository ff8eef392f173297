"""Credentials in URIs: the one place that decides what of a URI is secret (docs/security.md).
Standard library only, so every layer (also ``config``, which must not import MLflow) can
use it.

``redact_uri`` removes any RFC 3986 userinfo (also one written with a raw ``/``, ``?``,
``#`` or ``@`` in the password, or percent-escaped) and replaces the values of secret
query and fragment keys; hosts, IPv6 literals, ports and paths stay. Over-redaction is the
rule where a URI is ambiguous: never half a password printed.
"""

from __future__ import annotations

import re
from urllib.parse import unquote

_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]*):")
#: Query/fragment keys whose values are secrets (matched in the percent-decoded,
#: lower-cased key): token=, access_token=, password=, pwd=, secret=, api_key=,
#: X-Amz-Signature=, X-Amz-Credential=, sig= (Azure SAS), auth=, session=...
_SECRET_KEY = re.compile(r"token|pass|pwd|secret|key|auth|cred|sig|session")
REDACTED = "REDACTED"


def split_uri(uri: str) -> tuple[str, str | None, str | None, str, bool]:
    """(``scheme://`` prefix, strict userinfo, loose userinfo, the rest, has authority).

    Strict: RFC 3986, the authority ends at the first ``/``, ``?`` or ``#`` and its
    userinfo at the authority's last ``@``. Loose: the userinfo ends at the last ``@``
    after ``//``, so a password written with a raw ``/``, ``?``, ``#`` or ``@`` is
    still taken for userinfo (redaction must never keep half a password). The two differ
    only when an ``@`` follows a ``/``, ``?`` or ``#``."""
    m = _SCHEME.match(uri)
    if not m or not uri[m.end():].startswith("//"):
        return "", None, None, uri, False
    prefix, body = uri[: m.end() + 2], uri[m.end() + 2:]
    if body.startswith("/"):  # empty authority: sqlite:////abs/path, file:///...
        return prefix, None, None, body, True
    end = min((i for i in (body.find(c) for c in "/?#") if i >= 0), default=len(body))
    strict_at = body.rfind("@", 0, end)
    loose_at = body.rfind("@")
    strict = body[:strict_at] if strict_at >= 0 else None
    loose = body[:loose_at] if loose_at >= 0 else None
    return prefix, strict, loose, body[loose_at + 1:] if loose_at >= 0 else body, True


def _redact_params(text: str) -> tuple[str, bool]:
    """``text`` (a query or fragment) with the values of secret keys replaced."""
    found = False
    parts = []
    for item in re.split(r"([&;])", text):
        key, eq, _value = item.partition("=")
        if eq and _SECRET_KEY.search(unquote(key).lower()):
            item, found = f"{key}={REDACTED}", True
        parts.append(item)
    return "".join(parts), found


def redact_rest(rest: str) -> tuple[str, bool]:
    """host/path?query#fragment with secret query and fragment values replaced."""
    head, hash_, fragment = rest.partition("#")
    path, q, query = head.partition("?")
    query, in_query = _redact_params(query)
    fragment, in_fragment = _redact_params(fragment)
    return path + q + query + hash_ + fragment, in_query or in_fragment


def redact_uri(uri: str) -> str:
    """The URI without its credentials, safe to print, log and store: any userinfo
    (``user:password@``, also with raw or percent-escaped ``/ ? # @`` in the password)
    is removed and the values of secret query/fragment keys (``token=``, ``password=``,
    ...) are replaced by ``REDACTED``. IPv6 hosts (``[::1]:5000``) are kept."""
    prefix, _strict, _loose, rest, has_authority = split_uri(uri)
    if not has_authority:
        m = _SCHEME.match(uri)
        if not m:  # a plain path: no credentials possible
            return uri
        rest = uri[m.end():]
        # scheme:user:password@host (no //): drop everything up to the last @.
        return uri[: m.end()] + redact_rest(rest[rest.rfind("@") + 1:])[0]
    return prefix + redact_rest(rest)[0]


def has_credentials(uri: str) -> bool:
    """Whether ``uri`` carries userinfo or a secret query/fragment value."""
    return redact_uri(uri) != uri
