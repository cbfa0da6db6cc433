"""Where recordings and model banks are read from: a local path, or any fsspec URL (``file://``,
``s3://bucket/runs``, ``gs://``, ``memory://`` ...; a remote filesystem needs its own fsspec package,
such as ``s3fs``). Local paths stay :class:`~pathlib.Path`; a URL stays a string, so it reaches
fsspec unmangled (``Path`` folds ``//``). fsspec comes with torch; it is imported only for URLs.

Writing (recordings, results, banks) goes to local or shared-filesystem paths: a recording's crash
safety rests on flushing an open local file, and results and banks are written under a temporary name
and renamed, which object stores do not offer atomically.
"""

from __future__ import annotations

import re
from pathlib import Path

_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


def is_url(location: str | Path) -> bool:
    """Whether ``location`` is a URL (``scheme://...``) rather than a local path."""
    return isinstance(location, str) and bool(_SCHEME.match(location))


def location(value: str | Path) -> str | Path:
    """``value`` as percept keeps it: a URL string as it is, anything else as a :class:`Path`."""
    return value if is_url(value) else Path(value)


def join(base: str | Path, name: str) -> str | Path:
    """``base / name`` for a path or a URL."""
    return f"{base.rstrip('/')}/{name}" if is_url(base) else Path(base) / name


def _fs(url: str):
    try:
        from fsspec.core import url_to_fs
    except ImportError:
        raise OSError("reading URLs needs fsspec: pip install fsspec") from None
    try:
        return url_to_fs(url)
    except (ImportError, ValueError) as e:  # an unknown scheme, or its package missing
        raise OSError(f"no filesystem for this URL ({e})") from None
    except Exception as e:  # noqa: BLE001 - a filesystem's own failure to start (credentials, network)
        raise OSError(f"cannot open this URL's filesystem ({type(e).__name__}: {e})") from None


def read_bytes(where: str | Path) -> bytes:
    """The whole file at a path or URL; an :class:`OSError` if it cannot be read."""
    if not is_url(where):
        return Path(where).read_bytes()
    fs, path = _fs(where)
    try:
        return fs.cat_file(path)
    except FileNotFoundError:
        raise FileNotFoundError(2, "No such file or directory") from None


def is_file(where: str | Path) -> bool:
    """Whether a file is there; an :class:`OSError` where a URL's filesystem cannot be reached or
    asked (no package for its scheme, no access), so that is never mistaken for "not there"."""
    if not is_url(where):
        return Path(where).is_file()
    fs, path = _fs(where)
    return fs.isfile(path)


def is_dir(where: str | Path) -> bool:
    """Whether a folder is there (errors as :func:`is_file`)."""
    if not is_url(where):
        return Path(where).is_dir()
    fs, path = _fs(where)
    return fs.isdir(path)


def find(where: str, suffix: str) -> list[str]:
    """Files under the folder URL ``where`` whose names end in ``suffix``, as URLs, sorted."""
    fs, path = _fs(where)
    return sorted(fs.unstrip_protocol(p) for p in fs.find(path) if p.endswith(suffix))


def absolute(where: str | Path) -> str:
    """An absolute form for workers that may run elsewhere: a URL as it is, a path resolved."""
    return where if is_url(where) else str(Path(where).resolve())
