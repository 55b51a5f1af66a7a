"""Opening a store from a URI: a local folder by default, or an s3:// prefix.

S3 goes through pyarrow's S3FileSystem (the AWS C++ SDK). Keyword options are passed to
it as they are (endpoint_override, scheme, access_key, secret_key, session_token, region,
...); without them the SDK takes its usual environment variables (AWS_ACCESS_KEY_ID,
AWS_SECRET_ACCESS_KEY, AWS_SESSION_TOKEN, AWS_DEFAULT_REGION, AWS_PROFILE) and files.

Custom endpoints (MinIO, Ceph, moto): pyarrow 26's ``S3FileSystem(...)`` constructor
ignores AWS_ENDPOINT_URL and AWS_ENDPOINT_URL_S3 and goes to amazonaws.com, while its
``FileSystem.from_uri("s3://...")`` honours them (AWS_ENDPOINT_URL_S3 first; a value
without ``http://`` means https). So that a store behaves like the AWS CLI and boto3,
`open_store` reads those two variables itself, in that order, unless `endpoint_override`
is given or AWS_IGNORE_CONFIGURED_ENDPOINT_URLS is ``true``; a full URL works as an
endpoint override, its scheme included.

Uploads: a stream that is closed, even by an exception, becomes a complete object; the
store therefore writes each file's finished bytes in one call. ``allow_delayed_open``
is on by default so that a file under one part (10 MiB) goes up as a single PutObject;
larger ones use a multipart upload, which is equally invisible until it completes.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit
from urllib.request import url2pathname

import pyarrow.fs as pafs

from roverpipeline.storage.store import ArtifactStore

_ENDPOINT_VARIABLES = ("AWS_ENDPOINT_URL_S3", "AWS_ENDPOINT_URL")


def _endpoint_from_environment() -> dict[str, str]:
    if os.environ.get("AWS_IGNORE_CONFIGURED_ENDPOINT_URLS", "").lower() == "true":
        return {}
    for variable in _ENDPOINT_VARIABLES:
        if os.environ.get(variable):
            return {"endpoint_override": os.environ[variable]}
    return {}


def _open_s3(
    uri: str, bucket: str, prefix: str, options: dict[str, Any]
) -> tuple[pafs.FileSystem, str, str]:
    if not bucket:
        raise ValueError(f"store URI {uri!r} names no bucket; write s3://bucket/prefix")
    if "endpoint_override" not in options:
        options = {**_endpoint_from_environment(), **options}
    options.setdefault("allow_delayed_open", True)
    try:
        filesystem = pafs.S3FileSystem(**options)
    except TypeError as error:
        raise TypeError(f"store URI {uri!r}: bad S3 option ({error})") from None
    root = f"{bucket}/{prefix}" if prefix else bucket
    return filesystem, root, f"s3://{root}"


def open_store(uri: str, **s3_options: Any) -> ArtifactStore:
    """The store at `uri`: a folder path, ``file://`` URI or ``s3://bucket/prefix``."""
    filesystem, root, location = open_location(uri, **s3_options)
    return ArtifactStore(filesystem, root, location)


def open_location(uri: str, **s3_options: Any) -> tuple[pafs.FileSystem, str, str]:
    """(filesystem, root path in it, URI for messages) of a folder path, file:// or s3:// URI."""
    parts = urlsplit(uri)
    if parts.scheme == "s3":
        if parts.query or parts.fragment:
            raise ValueError(f"store URI {uri!r}: give S3 options as keywords, not in the URI")
        return _open_s3(uri, parts.netloc, parts.path.strip("/"), s3_options)
    if s3_options:
        raise TypeError(
            f"store URI {uri!r} is local; S3 options {sorted(s3_options)} apply "
            "to s3:// stores only"
        )
    if parts.scheme == "file":
        if parts.netloc not in ("", "localhost"):
            raise ValueError(f"store URI {uri!r}: file URIs on another host are not supported")
        path = url2pathname(parts.path)
    elif parts.scheme == "" or len(parts.scheme) == 1:  # a plain path, or a Windows drive
        path = uri
    else:
        raise ValueError(
            f"store URI {uri!r}: unsupported scheme {parts.scheme!r}; "
            "use a folder path, file:// or s3://"
        )
    if not path:
        raise ValueError("store URI is empty; give a folder path, file:// or s3:// URI")
    root = Path(path).expanduser().absolute().as_posix()
    return pafs.LocalFileSystem(), root, root
