"""Reliability issue 25, items 34-36: the codegen cache loads and writes only what this user owns.

The cache (``mpc.casadi_tools.compile_function``) used to load any ``.so`` with a matching
``.sha256`` from its folder, whoever could write there (34: a world-writable folder; 35: a library
owned by another user), running the library's constructor in this process, and to write the
generated C through a symbolic link planted at its name (36: the link's target overwritten). As ssh
does with its keys, the cache now refuses a folder (or a parent of it) that others can write, and
files that are symbolic links, owned by another user or writable by others, with an
:class:`mpc.casadi_tools.UnsafeCacheError` naming the path and what is wrong.

The planted library is a constructor that writes a marker file when the library is loaded: the
marker's absence is the proof that nothing planted ran. Two gcc runs in all (the planted library,
one real build of a one-multiplication Function); the other tests are refused before any compiler
runs.
"""

import os
import stat
import subprocess

import casadi as ca
import numpy as np
import pytest

import mpc.casadi_tools as casadi_tools
from mpc.casadi_tools import compile_function, library_path

PLANTED_C = r"""
#include <stdio.h>
#include <stdlib.h>
__attribute__((constructor)) static void planted(void) {
    const char *path = getenv("WMR_MPC_PLANTED_MARKER");
    FILE *f = path ? fopen(path, "w") : NULL;
    if (f) { fputs("the planted library ran", f); fclose(f); }
}
"""
#: Another user's id (nobody on most systems): the owner of the planted files when the tests run as root.
OTHER_UID = 65534 if os.geteuid() != 65534 else 65533


def doubling(name: str) -> ca.Function:
    x = ca.SX.sym("x")
    return ca.Function(name, [x], [2 * x], ["x"], ["y"])


@pytest.fixture(scope="module")
def planted_library(tmp_path_factory) -> bytes:
    """The bytes of a shared library whose constructor writes the file named by $WMR_MPC_PLANTED_MARKER."""
    folder = tmp_path_factory.mktemp("planted")
    source, lib = folder / "planted.c", folder / "planted.so"
    source.write_text(PLANTED_C)
    subprocess.run(["gcc", "-shared", "-fPIC", str(source), "-o", str(lib)], check=True, capture_output=True)
    return lib.read_bytes()


@pytest.fixture()
def marker(tmp_path, monkeypatch):
    path = tmp_path / "planted_library_ran"
    monkeypatch.setenv("WMR_MPC_PLANTED_MARKER", str(path))
    return path


def plant(f: ca.Function, library: bytes, owner: int | None = None) -> None:
    """Put ``library`` where the cache keeps the library of ``f``, with a matching checksum."""
    lib = library_path(f)
    lib.write_bytes(library)
    digest = lib.with_name(lib.name + ".sha256")
    digest.write_text(casadi_tools.hashlib.sha256(library).hexdigest() + "\n")
    if owner is not None:
        os.chown(lib, owner, owner)


def attempt(f: ca.Function) -> BaseException | None:
    """The error ``compile_function(f)`` raises, or None (the checks come after, in the test)."""
    try:
        compile_function(f)
    except Exception as err:  # noqa: BLE001 - the tests say which kind they expect
        return err
    return None


@pytest.mark.parametrize("mode", [0o777, 0o770, 0o1777, 0o757], ids=oct)
def test_a_folder_others_can_write_is_refused_before_anything_is_loaded(tmp_path, monkeypatch, marker,
                                                                        planted_library, mode):
    """Item 34: a world- (or group-) writable cache folder, sticky or not, holding a planted library with a
    matching checksum: refused, and the library's constructor does not run."""
    folder = tmp_path / "shared_cache"
    folder.mkdir()
    os.chmod(folder, mode)
    monkeypatch.setenv("WMR_MPC_CACHE", str(folder))
    f = doubling("probe_shared")
    plant(f, planted_library)
    error = attempt(f)
    assert not marker.exists(), "the planted library was loaded and its constructor ran"
    assert isinstance(error, casadi_tools.UnsafeCacheError) and isinstance(error, RuntimeError), error
    assert str(folder) in str(error) and "writable by its group or others" in str(error), error
    assert stat.S_IMODE(os.lstat(folder).st_mode) == mode  # left as it is: the user decides


def test_a_folder_of_another_user_or_under_an_open_parent_is_refused(tmp_path, monkeypatch, marker,
                                                                     planted_library):
    """Item 34, the other ways others can write the folder: it belongs to someone else (tested as root), or
    a parent of it is writable by others without the sticky bit (they can rename the folder and put theirs)."""
    open_parent = tmp_path / "open"
    open_parent.mkdir()
    os.chmod(open_parent, 0o777)
    folder = open_parent / "cache"
    folder.mkdir(mode=0o700)
    monkeypatch.setenv("WMR_MPC_CACHE", str(folder))
    f = doubling("probe_open_parent")
    plant(f, planted_library)
    error = attempt(f)
    assert not marker.exists(), "the planted library was loaded and its constructor ran"
    assert isinstance(error, casadi_tools.UnsafeCacheError), error
    assert f"{open_parent} (a parent of the cache folder {folder}) is writable by its group or others" in str(error)
    os.chmod(open_parent, 0o1777)  # sticky, as /tmp: others cannot rename what is ours, the folder is accepted
    assert casadi_tools.private_cache_dir() == folder
    if os.geteuid() == 0:
        os.chown(folder, OTHER_UID, OTHER_UID)
        error = attempt(f)
        assert not marker.exists()
        assert isinstance(error, casadi_tools.UnsafeCacheError), error
        assert f"{folder} is owned by uid {OTHER_UID}" in str(error), error
    else:  # not root: no file can be given away, so the owner comparison is checked for another uid
        with pytest.raises(casadi_tools.UnsafeCacheError, match=f"is owned by uid {os.geteuid()}, not by uid"):
            casadi_tools.check_private(folder, directory=True, uid=os.geteuid() + 1)


@pytest.mark.parametrize("foreign", [".so", ".so.sha256"])
def test_a_library_owned_by_another_user_is_refused(tmp_path, monkeypatch, marker, planted_library, foreign):
    """Item 35: a private folder (0700, ours) holding a library, or its checksum, that another user owns:
    refused (it was loaded), naming the file."""
    folder = tmp_path / "cache"
    folder.mkdir(mode=0o700)
    monkeypatch.setenv("WMR_MPC_CACHE", str(folder))
    f = doubling("probe_foreign")
    plant(f, planted_library)
    path = library_path(f).with_name(library_path(f).stem + foreign)
    if os.geteuid() == 0:
        os.chown(path, OTHER_UID, OTHER_UID)
        error = attempt(f)
        assert not marker.exists(), "the planted library was loaded and its constructor ran"
        assert isinstance(error, casadi_tools.UnsafeCacheError), error
        assert f"{path} is owned by uid {OTHER_UID}, not by uid 0" in str(error), error
    else:  # not root: no file can be given away, so the owner comparison is checked for another uid
        with pytest.raises(casadi_tools.UnsafeCacheError, match=f"{path} is owned by uid {os.geteuid()}, not"):
            casadi_tools.check_private(path, uid=os.geteuid() + 1)


def test_files_that_are_links_or_writable_by_others_are_refused(tmp_path, monkeypatch, marker, planted_library):
    """A library that is a symbolic link (to a planted one elsewhere), or writable by its group: refused."""
    folder = tmp_path / "cache"
    folder.mkdir(mode=0o700)
    monkeypatch.setenv("WMR_MPC_CACHE", str(folder))
    f = doubling("probe_link")
    plant(f, planted_library)
    lib = library_path(f)
    elsewhere = tmp_path / "elsewhere.so"
    lib.replace(elsewhere)
    lib.symlink_to(elsewhere)
    error = attempt(f)
    assert not marker.exists(), "the planted library was loaded and its constructor ran"
    assert isinstance(error, casadi_tools.UnsafeCacheError), error
    assert f"{lib} is a symbolic link" in str(error), error
    lib.unlink()
    elsewhere.replace(lib)
    os.chmod(lib, 0o664)
    error = attempt(f)
    assert not marker.exists()
    assert isinstance(error, casadi_tools.UnsafeCacheError), error
    assert f"{lib} is writable by its group or others (mode 0o664)" in str(error), error


def test_a_link_planted_at_the_generated_source_is_not_followed(tmp_path, monkeypatch):
    """Item 36: a symbolic link at the name of the generated C, pointing at a file of the user: refused, and
    the file it points at keeps its content (it was overwritten with the generated C)."""
    folder = tmp_path / "cache"
    folder.mkdir(mode=0o700)
    monkeypatch.setenv("WMR_MPC_CACHE", str(folder))
    victim = tmp_path / "precious.txt"
    victim.write_text("precious")
    f = doubling("probe_source_link")
    source = library_path(f).with_suffix(".c")
    source.symlink_to(victim)
    error = attempt(f)
    assert victim.read_text() == "precious", "the link was followed: its target now holds generated C"
    assert isinstance(error, casadi_tools.UnsafeCacheError), error
    assert f"{source} is a symbolic link" in str(error), error
    assert not library_path(f).exists()  # refused before building


def test_a_fresh_cache_is_private_and_reused(tmp_path, monkeypatch):
    """The folder (and its missing parents) is created 0700 and the built files are the user's, 0700
    (library) and 0600 (C source, checksum), even under umask 0; no temporary file is left; the second
    call loads the same library without building it again; the compiled Function doubles its input."""
    folder = tmp_path / "a" / "b" / "cache"
    monkeypatch.setenv("WMR_MPC_CACHE", str(folder))
    f = doubling("probe_fresh")
    old_umask = os.umask(0)
    try:
        compiled = compile_function(f)
    finally:
        os.umask(old_umask)
    assert float(compiled(1.25)) == 2.5
    for path in (tmp_path / "a", tmp_path / "a" / "b", folder):
        assert stat.S_IMODE(os.lstat(path).st_mode) == 0o700, path
    lib = library_path(f)
    modes = {p.name: stat.S_IMODE(os.lstat(p).st_mode) for p in folder.iterdir()}
    assert modes == {lib.name: 0o700, lib.stem + ".c": 0o600, lib.name + ".sha256": 0o600}, modes
    assert all(os.lstat(p).st_uid == os.geteuid() for p in folder.iterdir())
    before = os.lstat(lib)
    again = compile_function(f)
    after = os.lstat(lib)
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    np.testing.assert_array_equal(np.asarray(again(np.array([3.0]))), [[6.0]])


def test_check_private_reports_what_is_wrong(tmp_path):
    """The check itself: a private folder and file pass (their lstat is returned); each fault is named."""
    folder = tmp_path / "private"
    folder.mkdir(mode=0o700)
    file = folder / "data"
    file.write_bytes(b"x")
    os.chmod(file, 0o644)
    assert casadi_tools.check_private(folder, directory=True).st_ino == os.lstat(folder).st_ino
    assert casadi_tools.check_private(file).st_size == 1
    with pytest.raises(casadi_tools.UnsafeCacheError, match=f"{file} is not a folder"):
        casadi_tools.check_private(file, directory=True)
    with pytest.raises(casadi_tools.UnsafeCacheError, match=f"{folder} is not a regular file"):
        casadi_tools.check_private(folder)
    with pytest.raises(FileNotFoundError):
        casadi_tools.check_private(folder / "missing")


def test_the_cache_is_never_a_relative_folder_by_accident(tmp_path, monkeypatch):
    """A relative $XDG_CACHE_HOME is ignored (the XDG specification requires an absolute path): it would put
    the cache, code that this process loads, in whatever the current directory is."""
    monkeypatch.delenv("WMR_MPC_CACHE", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/cache")
    assert casadi_tools.cache_dir() == tmp_path / ".cache" / "wmr-mpc"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert casadi_tools.cache_dir() == tmp_path / "xdg" / "wmr-mpc"
    monkeypatch.setenv("WMR_MPC_CACHE", str(tmp_path / "mine"))
    assert casadi_tools.cache_dir() == tmp_path / "mine"
