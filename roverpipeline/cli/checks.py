"""Cheap checks of the drops, stores, folders and files a command is given, made before Prefect,
a flow or pyarrow loads: a wrong argument ends the command within a fraction of a second with
one line, `error: PATH: what is wrong; what to do`, and exit status 2.

Only the standard library: a local path is looked at (does it exist, is it a folder, may this
user read or write it, does a drop hold any file); an s3:// URI only has its syntax checked, as
listing it needs the network and credentials. The URI forms are those of storage.uri: a folder
path, file:// or s3://bucket/prefix.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from urllib.parse import urlsplit
from urllib.request import url2pathname

from roverpipeline.cli.common import fail

FORMS = "a folder path, file:// or s3://bucket/prefix"


def local_path(uri: str, what: str) -> Path | None:
    """The path a drop or store URI names on this machine; None for s3:// (syntax checked)."""
    parts = urlsplit(uri)
    if parts.scheme == "s3":
        if not parts.netloc:
            fail(f"{uri}: the {what} URI names no bucket; write s3://bucket/prefix")
        if parts.query or parts.fragment:
            fail(
                f"{uri}: the {what} URI holds ? or #; give S3 settings in the AWS_* environment "
                "variables, not in the URI"
            )
        return None
    if parts.scheme == "file":
        if parts.netloc not in ("", "localhost"):
            fail(f"{uri}: a file:// URI on another host; mount it and give its local path")
        path = url2pathname(parts.path)
    elif parts.scheme == "" or len(parts.scheme) == 1:  # a plain path, or a Windows drive
        path = uri
    else:
        fail(f"{uri}: unsupported scheme {parts.scheme!r} for the {what}; give {FORMS}")
    if not path:
        fail(f"the {what} is empty; give {FORMS}")
    return Path(path).expanduser().absolute()


def _stat(path: Path, shown: str) -> os.stat_result | None:
    """os.stat of `path`; None where nothing is there. A parent this user may not enter ends
    the command (Path.exists would raise PermissionError)."""
    try:
        return os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        return None
    except PermissionError:
        fail(f"{shown}: permission denied on the way there; check the permissions of its parents")
    except OSError as err:
        fail(f"{shown}: {err.strerror or err}; check the path")


def _first_file(folder: Path) -> tuple[bool, list[str]]:
    """Whether any file lies below `folder` (the walk stops at the first), and the folders on
    the way that could not be read. Links to folders are followed, each folder once."""
    todo, seen, unreadable = [str(folder)], set(), []
    while todo:
        current = todo.pop()
        try:
            with os.scandir(current) as entries:
                for entry in entries:
                    try:
                        if entry.is_file():
                            return True, unreadable
                        if entry.is_dir():
                            info = entry.stat()
                            if (info.st_dev, info.st_ino) not in seen:
                                seen.add((info.st_dev, info.st_ino))
                                todo.append(entry.path)
                    except OSError:  # gone meanwhile, or a link to nowhere
                        continue
        except OSError:
            unreadable.append(current)
    return False, unreadable


def check_drop(uri: str, option: str = "DROP") -> None:
    """A local drop is a readable folder with at least one file somewhere below it (whatever
    its layout); an s3:// one a URI with a bucket."""
    path = local_path(uri, "drop")
    if path is None:
        return
    info = _stat(path, uri)
    if info is None:
        fail(f"{uri}: no such folder; give the folder the drop was delivered to ({option})")
    if not stat.S_ISDIR(info.st_mode):
        fail(f"{uri}: is a file, not a folder; give the folder that holds the drop ({option})")
    if not os.access(path, os.R_OK | os.X_OK):
        fail(
            f"{uri}: this user may not read the folder; make it readable (chmod u+rx) or run as its owner"
        )
    found, unreadable = _first_file(path)
    if found:
        return
    if unreadable:
        fail(
            f"{uri}: no readable file below it ({len(unreadable)} folders could not be read, "
            f"such as {unreadable[0]}); check their permissions"
        )
    fail(f"{uri}: the folder holds no files; give the folder the drop was delivered to ({option})")


def _writable_place(shown: str, path: Path, noun: str, what_to_give: str) -> None:
    """`path` is an existing folder this user may write in, or can be made: it is not a file
    and its nearest existing parent is a writable folder. Messages start with `shown`."""
    itself = Path(shown).expanduser().absolute() == path
    for place in (path, *path.parents):
        info = _stat(place, shown)
        if info is None:
            continue
        named = "" if itself and place == path else f"{place} "
        if not stat.S_ISDIR(info.st_mode):
            if not named:
                fail(f"{shown}: is a file, not {noun}; give {what_to_give}")
            fail(f"{shown}: {named}is a file, so {noun} cannot be made there; give {what_to_give}")
        if place == path and not os.access(place, os.R_OK | os.W_OK | os.X_OK):
            where = f"in {place}" if named else "in the folder"
            fail(f"{shown}: this user may not write {where}; choose a folder you can write to")
        if place != path and not os.access(place, os.W_OK | os.X_OK):
            fail(
                f"{shown}: cannot be made, as this user may not write in {place}; "
                "choose a folder you can write to"
            )
        return


def check_store(uri: str, *, must_exist: bool = False) -> None:
    """A local store is a folder, or a path one can be made at (its nearest existing parent a
    writable folder); with `must_exist`, a readable folder that is there. s3://: syntax only."""
    path = local_path(uri, "store")
    if path is None:
        return
    if not must_exist:
        _writable_place(
            uri, path, "a store folder", f"a folder for the store, new or not ({FORMS})"
        )
        return
    info = _stat(path, uri)
    if info is None:
        fail(f"{uri}: no store there; give the folder a run wrote its store to ({FORMS})")
    if not stat.S_ISDIR(info.st_mode):
        fail(f"{uri}: is a file, not a store folder; give the store's folder ({FORMS})")
    if not os.access(path, os.R_OK | os.X_OK):
        fail(f"{uri}: this user may not read the store; make it readable or run as its owner")


def check_output_folder(path: Path, option: str) -> None:
    """A folder to write into (`--out`, `--plots`): there and writable, or possible to make."""
    _writable_place(str(path), path.expanduser().absolute(), "a folder", f"a folder for {option}")


def check_output_file(path: Path, option: str) -> None:
    """A file to write (`--json`): not a folder, and its folder there and writable or possible
    to make."""
    full = path.expanduser().absolute()
    info = _stat(full, str(path))
    if info is not None and stat.S_ISDIR(info.st_mode):
        fail(f"{path}: is a folder; give a file name for {option}")
    if info is not None and not os.access(full, os.W_OK):
        fail(f"{path}: this user may not write the file ({option}); choose another file")
    _writable_place(str(path), full.parent, "its folder", f"a file you can write ({option})")


def check_input_folder(path: Path, option: str) -> None:
    """A folder to read (`--truth`): there, a folder, and readable."""
    info = _stat(path.expanduser().absolute(), str(path))
    if info is None:
        fail(f"{path}: no such folder ({option})")
    if not stat.S_ISDIR(info.st_mode):
        fail(f"{path}: is a file, not a folder ({option})")
    if not os.access(path, os.R_OK | os.X_OK):
        fail(f"{path}: this user may not read the folder ({option}); make it readable")


def check_input_file(path: Path, option: str) -> None:
    """A file to read (`--detector`, `--paper`): there, a file, and readable."""
    info = _stat(path.expanduser().absolute(), str(path))
    if info is None:
        fail(f"{path}: no such file ({option})")
    if stat.S_ISDIR(info.st_mode):
        fail(f"{path}: is a folder, not a file ({option})")
    if not os.access(path, os.R_OK):
        fail(f"{path}: this user may not read the file ({option}); make it readable")
