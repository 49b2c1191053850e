"""Atomic output: write to a temporary name beside the target, then rename.

A crash or a user error half-way never leaves a half-written output under the final name.
"""

from __future__ import annotations

import contextlib
import functools
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tagloc_cli.errors import OutputError, TaglocError


@contextlib.contextmanager
def atomic_path(target: Path | str, *, directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; on success rename it to ``target``.

    With ``directory=True`` the yielded path does not exist yet (writers such as rosbags'
    rosbag2 Writer insist on creating the folder themselves); whatever is at ``target`` is
    replaced. On failure the temporary file or folder is removed and the error re-raised.
    """
    target = Path(target)
    check_replace(target, directory=directory)  # the last guard: the CLI checks before any work
    parent = target.parent if str(target.parent) else Path(".")
    make_parents(target)
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=parent))
    tmp = tmp_dir / target.name
    try:
        yield tmp
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        elif target.exists() or target.is_symlink():
            target.unlink()
        os.replace(tmp, target)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)


# The files at a folder's top that mark it as a tagloc command's output: sets, as one generic
# name alone (a user's run.json, metrics.json) proves nothing. A rosbag2 folder is recognised
# apart: by its metadata.yaml and its files.
OUTPUT_MARKERS: tuple[frozenset[str], ...] = (
    frozenset({"run.json", "trajectory.tum"}),  # a run folder
    frozenset({"metrics.json", "report.md"}),  # an evaluate report
    frozenset({"experiment.json", "table1.md"}),  # an experiment folder
    frozenset({"sweep.json", "sweep.md"}),  # an experiment sweep folder
    frozenset({"summary.json", "trials.csv", "best_params.yaml"}),  # a tune folder
    frozenset({"batch.json", "results.csv"}),  # a batch folder
)


# What reading and parsing a marker file tagloc may not have written can raise: besides the
# parsers' own errors, PyYAML's ValueError on a date that does not exist (2024-13-01) and either
# parser's RecursionError on deep nesting. Any of them says only: not a tagloc output.
_UNPARSED = (OSError, ValueError, RecursionError)  # ValueError: UnicodeDecodeError, JSONDecodeError


def _is_batch_case(folder: Path) -> bool:
    """A batch case folder: its metrics.json (the only file a failed case has) is a case record."""
    import json

    try:
        doc = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
    except _UNPARSED:
        return False
    return isinstance(doc, dict) and "tagloc_version" in doc and "case" in doc and "key" in doc


def holds(out: Path | str, inp: Path | str) -> str | None:
    """'is' when ``inp`` is ``out``, 'holds' when it is inside it, else None (symlinks
    resolved)."""
    try:
        o, i = Path(out).resolve(), Path(inp).resolve()
    except (OSError, RuntimeError):  # a symlink loop, a deleted cwd: the writer says what is wrong
        return None
    return "is" if i == o else "holds" if o in i.parents else None


def check_not_cwd(target: Path | str, what: str = "output") -> None:
    """Refuse an output that is the current folder or one above it (``--out .``, ``--out ..``):
    replacing it would pull the folder from under the shell that runs the command."""
    if (rel := holds(target, ".")) is not None:
        raise OutputError(f"{what} {str(target)!r} {rel} the current folder; expected a new "
                          "folder's name (e.g. --out run1)")


def _rosbag2_files(folder: Path) -> tuple[set[str], str] | None:
    """The files of the rosbag2 bag ``folder`` holds (metadata.yaml and the storage files it
    names) and its ros_distro, or None when its metadata.yaml is no rosbag2 bag's."""
    import yaml

    try:
        meta = yaml.safe_load((folder / "metadata.yaml").read_text(encoding="utf-8"))
        info = meta["rosbag2_bagfile_information"]
        paths = info["relative_file_paths"]
    except (*_UNPARSED, yaml.YAMLError, KeyError, TypeError):
        return None
    if not isinstance(paths, list):
        return None
    return {"metadata.yaml", *(str(p) for p in paths)}, str(info.get("ros_distro"))


_MAX_LISTED = 10_000  # files counted before saying "more than" (--out ~ must not walk a disk)


def _some_files(folder: Path) -> list[str]:
    """Up to ``_MAX_LISTED + 1`` files under ``folder`` (relative names), the shallowest first."""
    found: list[str] = []
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames.sort()
        rel = Path(dirpath).relative_to(folder)
        for f in sorted(filenames):
            found.append(str(rel / f) if str(rel) != "." else f)
            if len(found) > _MAX_LISTED:
                return found
    return found


def foreign_content(folder: Path) -> str | None:
    """Why ``folder`` is not a tagloc output that ``--force`` may replace, or None when it may
    be replaced: empty, a run / report / experiment / sweep / tune / batch (case) folder (its
    marker file at the top), or a rosbag2 folder tagloc wrote (ros_distro 'rosbags') holding only
    its bag's files (a simulated log)."""
    try:
        names = {p.name for p in folder.iterdir()}
    except OSError as exc:
        return f"cannot be read ({exc.strerror or exc})"
    if not names:
        return None
    if any(marker <= names for marker in OUTPUT_MARKERS):
        return None
    if "metrics.json" in names and _is_batch_case(folder):
        return None
    if "metadata.yaml" in names and (bag := _rosbag2_files(folder)) is not None:
        bag_files, distro = bag
        # tagloc's writer (rosbags') records ros_distro 'rosbags'; a robot's recording names its
        # ROS distribution, and a recording cannot be made again
        if distro != "rosbags":
            return (f"is a rosbag2 recording (ros_distro {distro!r}), not a log tagloc "
                    "simulated")
        others = [f for f in _some_files(folder) if f not in bag_files]
        if not others:
            return None
        return (f"is a rosbag2 folder that also holds {len(others)} other file(s), e.g. "
                f"{others[0]!r}")
    files = _some_files(folder)
    if not files:
        return "holds folders but no tagloc output"
    count = f"more than {_MAX_LISTED}" if len(files) > _MAX_LISTED else str(len(files))
    return f"holds {count} file(s) that are not a tagloc output's, e.g. {files[0]!r}"


def check_replaceable(folder: Path | str, what: str = "output") -> None:
    """Refuse to replace an existing folder that is not recognisably a tagloc output: ``--force``
    replaces a run, a report, a simulated log..., never a user's project folder."""
    folder = Path(folder)
    why = foreign_content(folder)
    if why is not None:
        raise OutputError(f"{what} {str(folder)!r} {why}; --force replaces only a tagloc output "
                          "folder (or an empty one): choose another --out")


def check_replace(target: Path | str, *, directory: bool, what: str = "output",
                  force: bool = True) -> None:
    """Refuse to write an output over what it may not replace: a folder over a file or a file
    over a folder (a symlink counts as what it points to), the current folder or one above it,
    an existing path without ``force``, a folder that is no tagloc output (check_replaceable).

    The CLI checks before any work (cli/common.check_output_path); atomic_path again, with
    ``force``, as the last guard before it renames.
    """
    target = Path(target)
    if directory and target.exists() and not target.is_dir():
        raise OutputError(f"{what} {str(target)!r} is a file, not a folder; expected a folder "
                          "name (an output folder never replaces a file)")
    if not directory and target.is_dir():
        raise OutputError(f"{what} {str(target)!r} is a folder; expected a file name (an output "
                          "file never replaces a folder)")
    check_not_cwd(target, what)
    if target.exists() and not force:
        raise OutputError(f"{what} {str(target)!r} exists; pass --force to overwrite it")
    if directory and target.is_dir() and not target.is_symlink():
        check_replaceable(target, what)


def _nearest_existing(path: Path) -> Path:
    p = path
    while not (p.exists() or p.is_symlink()) and p != p.parent:
        p = p.parent
    return p


def check_writable(target: Path | str) -> None:
    """Refuse, before any work, an output that cannot be written.

    The nearest existing folder above ``target`` must be a folder in which a file can be
    created (missing folders in between are created when the output is written). The check
    creates and removes a probe file, so it sees what the writer will see (read-only mounts,
    ACLs, root's rights) rather than what the mode bits suggest.
    """
    target = Path(target)
    if target.exists() and target.is_dir() and not os.access(target, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write {str(target)!r}: permission denied")
    anchor = _nearest_existing(target.absolute().parent)
    if not anchor.is_dir():
        raise OutputError(f"cannot write {str(target)!r}: {str(anchor)!r} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".tagloc-probe.", suffix=".tmp", dir=anchor)
    except PermissionError:
        raise OutputError(f"cannot write {str(target)!r}: permission denied") from None
    except OSError as exc:
        raise OutputError(f"cannot write {str(target)!r}: {exc.strerror or exc}") from None
    os.close(fd)
    os.unlink(probe)


def make_parents(target: Path | str) -> None:
    """Create the missing folders above ``target`` (as ``mkdir -p``), as one-line errors."""
    target = Path(target)
    parent = target.parent if str(target.parent) else Path(".")
    if parent.is_dir():
        return
    check_writable(target)
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create folder {str(parent)!r}: {exc.strerror or exc}") from None


def check_input_file(path: Path | str, what: str, error: type[TaglocError] = TaglocError) -> None:
    """A path that must be an existing file: say whether it is missing or a folder."""
    path = Path(path)
    if path.is_dir():
        raise error(f"{what} {str(path)!r} is a folder; expected a file")
    if not path.is_file():
        raise error(f"{what} {str(path)!r} does not exist")


def read_text(path: Path | str, what: str, error: type[TaglocError] = TaglocError) -> str:
    """A text input file's contents as UTF-8: a file of other bytes (a binary file, a Latin-1
    export) or one that cannot be read is a one-line ``error`` naming it."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{what} {str(path)!r} is not UTF-8 text (byte {exc.start} is "
                    f"0x{exc.object[exc.start]:02x}); expected a YAML text file") from None
    except OSError as exc:
        raise error(f"cannot read {what} {str(path)!r}: {exc.strerror or exc}") from None


class _DuplicateKeyError(Exception):
    def __init__(self, key: Any, line: int, first_line: int) -> None:
        super().__init__(key, line, first_line)
        self.key, self.line, self.first_line = key, line, first_line


@functools.cache
def _unique_key_loader() -> Any:
    """PyYAML's safe loader refusing a key given twice in one mapping.

    DEPARTURE: PyYAML keeps the last of two equal keys without a word (YAML says keys are
    unique); a parameters file with ``alpha1`` twice, a manifest with two parameter sets of one
    name, would silently lose one. Merge keys (``<<``) may still be overridden, as YAML says.
    """
    import yaml

    # PERF: libyaml's parser where PyYAML has it (the same objects; 10x faster)
    base = getattr(yaml, "CSafeLoader", yaml.SafeLoader)

    class UniqueKeyLoader(base):  # type: ignore[misc, valid-type]
        def construct_mapping(self, node: Any, deep: bool = False) -> Any:
            seen: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                line = key_node.start_mark.line + 1
                try:
                    if key in seen:
                        raise _DuplicateKeyError(key, line, seen[key])
                    seen[key] = line
                except TypeError:  # an unhashable key: the base class says so
                    pass
            return super().construct_mapping(node, deep)

    return UniqueKeyLoader


def read_yaml(path: Path | str, what: str, error: type[TaglocError] = TaglocError) -> Any:
    """A YAML input file parsed (safe types only), every failure a one-line ``error`` naming
    the file: not UTF-8, unreadable, not YAML (with its line), a key given twice."""
    import yaml

    text = read_text(path, what, error)
    try:
        return yaml.load(text, Loader=_unique_key_loader())
    except _DuplicateKeyError as dup:
        raise error(f"{what} {str(path)!r} line {dup.line}: key {dup.key!r} given twice (also "
                    f"on line {dup.first_line}); expected each key once") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise error(f"{what} {str(path)!r} is not valid YAML{at}") from None


def write_text_atomic(target: Path | str, text: str) -> None:
    with atomic_path(target) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_bytes_atomic(target: Path | str, data: bytes) -> None:
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)
