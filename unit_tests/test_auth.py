"""The deployment key: made private, read back, refused when missing, malformed or readable by others."""

from __future__ import annotations

import os
import pickle
import sys
import threading
import time

import pytest

from drivers.auth import KEY_FILE_ENV, AuthKey, KeyFileError, read_key_file, resolve_key_file, write_key_file


def test_a_written_key_reads_back_as_the_same_key_and_is_private(tmp_path):
    path = tmp_path / "lab.key"
    made = write_key_file(path)
    assert (os.stat(path).st_mode & 0o777) == 0o600
    again = read_key_file(path)
    assert again.key_id == made.key_id
    assert again.verify(b"record", made.tag(b"record"))


def test_keygen_never_replaces_an_existing_key_unless_asked(tmp_path):
    path = tmp_path / "lab.key"
    first = write_key_file(path)
    with pytest.raises(KeyFileError, match="exists already"):
        write_key_file(path)
    assert read_key_file(path).key_id == first.key_id
    assert write_key_file(path, overwrite=True).key_id != first.key_id


def test_a_key_file_others_can_read_is_refused(tmp_path):
    path = tmp_path / "lab.key"
    write_key_file(path)
    os.chmod(path, 0o644)
    with pytest.raises(KeyFileError, match="chmod 600"):
        read_key_file(path)


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "not a pcnl-twin key file"),
        ("pcnl-twin-key-v1 zz", "not hexadecimal"),
        ("pcnl-twin-key-v1 abcd", "2 bytes"),
        ("ssh-rsa AAAA", "not a pcnl-twin key file"),
    ],
)
def test_a_malformed_key_file_is_refused_with_what_is_wrong(tmp_path, text, match):
    path = tmp_path / "bad.key"
    path.write_text(text)
    os.chmod(path, 0o600)
    with pytest.raises(KeyFileError, match=match):
        read_key_file(path)


def test_no_key_at_all_is_an_error_that_says_how_to_make_one(monkeypatch, tmp_path):
    monkeypatch.delenv(KEY_FILE_ENV, raising=False)
    with pytest.raises(KeyFileError, match="pcnl-twin keygen"):
        resolve_key_file(None)
    with pytest.raises(KeyFileError, match="does not exist"):
        resolve_key_file(tmp_path / "missing.key")
    write_key_file(tmp_path / "env.key")
    monkeypatch.setenv(KEY_FILE_ENV, str(tmp_path / "env.key"))
    assert resolve_key_file(None).key_id == read_key_file(tmp_path / "env.key").key_id


def test_the_key_file_error_never_contains_the_key(tmp_path):
    path = tmp_path / "lab.key"
    write_key_file(path)
    secret = path.read_text().split()[1]
    os.chmod(path, 0o640)
    with pytest.raises(KeyFileError) as e:
        read_key_file(path)
    assert secret not in str(e.value) and secret[:16] not in str(e.value)


def test_keygen_command_writes_a_key_and_prints_only_its_id(tmp_path, capsys):
    from twin.cli import main

    path = tmp_path / "k"
    assert main(["keygen", "--out", str(path)]) == 0
    out = capsys.readouterr().out
    assert read_key_file(path).key_id in out and path.read_text().split()[1] not in out
    assert main(["keygen", "--out", str(path)]) == 2
    assert "exists already" in capsys.readouterr().err


def test_two_generated_keys_do_not_verify_each_others_tags():
    a, b = AuthKey.generate(), AuthKey.generate()
    assert not b.verify(b"x", a.tag(b"x")) and a.key_id != b.key_id


def test_tagging_a_record_keeps_the_gil_so_another_busy_thread_cannot_stall_it():
    """CPython's one-shot hmac.digest releases the GIL on every call; getting it back waits for the
    thread that took it (up to the switch interval: ~2 ms per tag beside a busy thread, measured).
    With a 1 s switch interval, a spinning thread can only run while the tagging thread lets go of
    the GIL: its counter must not move across the tags."""
    key = AuthKey.generate()
    counter = [0]
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            counter[0] += 1

    old = sys.getswitchinterval()
    sys.setswitchinterval(1.0)
    spinner = threading.Thread(target=spin, daemon=True)
    try:
        spinner.start()
        deadline = time.monotonic() + 10.0
        while counter[0] == 0 and time.monotonic() < deadline:
            time.sleep(0.001)  # hands the GIL to the spinner until it is forced to give it back
        assert counter[0] > 0, "the spinning thread never ran"
        before = counter[0]
        for i in range(3):
            key.tag(b"record %d" % i)
        assert counter[0] == before
    finally:
        stop.set()
        sys.setswitchinterval(old)
        spinner.join(timeout=10.0)


def test_a_key_survives_pickling_with_the_same_tags():
    key = AuthKey.generate()
    copy = pickle.loads(pickle.dumps(key))
    assert copy.key_id == key.key_id and copy.tag(b"x") == key.tag(b"x")
    assert copy.verify(b"x", key.tag(b"x")) and not copy.verify(b"y", key.tag(b"x"))
