"""store.py: opening both store forms, the layout, dtype, shape and completeness checks, damaged
stores named in one line, finding the data and downloading it atomically with a fake
downloader, and the ``python -m dp_tutorial.store`` command that fetches and checks it."""

import hashlib
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import zarr
from synthetic import TINY_LENGTHS, chunk_files, put_array, write_store

from dp_tutorial import store as S
from dp_tutorial.dataset import PushTStateDataset
from dp_tutorial.store import download_pusht, get_data_path, open_pusht_zarr

# ---------------------------------------------------------------- opening stores


def test_both_tiny_store_forms_open_with_the_same_content(tiny_dir, tiny_zip):
    for path in (tiny_dir, tiny_zip):
        root = open_pusht_zarr(path)
        np.testing.assert_array_equal(root["meta/episode_ends"][:], np.cumsum(TINY_LENGTHS))
        assert root["data/img"].shape == (sum(TINY_LENGTHS), 8, 8, 3)


def test_missing_path_names_the_expected_layout(tmp_path):
    with pytest.raises(FileNotFoundError, match="meta/episode_ends"):
        open_pusht_zarr(tmp_path / "nowhere.zarr")


def test_a_file_that_is_not_a_store_is_refused(tmp_path):
    bogus = tmp_path / "notes.zarr.zip"
    bogus.write_text("hello")
    with pytest.raises(ValueError, match="not a zarr store"):
        open_pusht_zarr(bogus)
    empty_zip = tmp_path / "empty.zip"
    zipfile.ZipFile(empty_zip, "w").close()
    with pytest.raises(ValueError, match="not a zarr store"):
        open_pusht_zarr(empty_zip)
    with pytest.raises(ValueError, match="not a zarr store"):
        open_pusht_zarr(tmp_path)  # a plain folder


def test_store_whose_arrays_disagree_on_length_is_refused(tmp_path):
    path = tmp_path / "short.zarr"
    root = zarr.open_group(str(path), mode="w")
    write_store(root, skip=("data/action",))
    put_array(root, "data/action", np.zeros((5, 2), np.float32))
    with pytest.raises(ValueError, match="ends at frame 30"):
        open_pusht_zarr(path)


def test_store_without_an_array_names_it(tmp_path):
    path = tmp_path / "partial.zarr"
    write_store(zarr.open_group(str(path), mode="w"), skip=("data/img", "data/keypoint"))
    with pytest.raises(ValueError, match="lacks data/img, data/keypoint") as error:
        open_pusht_zarr(path)
    assert "data/state" in str(error.value)  # the layout is spelled out


def test_real_store_opens_from_directory_and_zip_alike(zarr_dir, zarr_zip):
    from_dir, from_zip = open_pusht_zarr(zarr_dir), open_pusht_zarr(zarr_zip)
    np.testing.assert_array_equal(
        from_dir["meta/episode_ends"][:], from_zip["meta/episode_ends"][:]
    )
    np.testing.assert_array_equal(from_dir["data/action"][:500], from_zip["data/action"][:500])
    np.testing.assert_array_equal(from_dir["data/img"][777], from_zip["data/img"][777])


# ---------------------------------------------------------------- finding and downloading


@pytest.fixture
def no_local_data(tmp_path, monkeypatch) -> Path:
    """No $DP_TUTORIAL_DATA and an empty data/ folder: get_data_path must download."""
    monkeypatch.delenv(S.ENV_VAR, raising=False)
    data_dir = tmp_path / "data"
    monkeypatch.setattr(S, "DEFAULT_DATA_DIR", data_dir)
    return data_dir


def test_lookup_order_argument_then_variable_then_data_dir(tiny_dir, tiny_zip, monkeypatch):
    folder = tiny_dir.parent  # holds both forms; the directory is preferred
    monkeypatch.setenv(S.ENV_VAR, str(tiny_zip))
    assert get_data_path(folder) == tiny_dir
    assert get_data_path(tiny_zip) == tiny_zip
    assert get_data_path() == tiny_zip
    monkeypatch.delenv(S.ENV_VAR)
    monkeypatch.setattr(S, "DEFAULT_DATA_DIR", folder)
    assert get_data_path(download=False) == tiny_dir
    renamed = tiny_dir.rename(folder / "my_pusht.zarr")  # a store by any name, named directly
    assert get_data_path(renamed) == renamed


def test_a_named_place_without_data_is_an_error_not_a_download(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="path="):
        get_data_path(tmp_path / "missing", downloader=pytest.fail)
    monkeypatch.setenv(S.ENV_VAR, str(tmp_path))
    with pytest.raises(FileNotFoundError, match=S.ENV_VAR):
        get_data_path(downloader=pytest.fail)


def test_no_data_and_no_download_says_where_to_put_it(no_local_data):
    with pytest.raises(FileNotFoundError, match=S.ZIP_NAME) as error:
        get_data_path(download=False)
    assert str(no_local_data.resolve()) in str(error.value)


def test_download_is_atomic_and_verified(tmp_path):
    payload = b"pretend zip bytes" * 1000

    def good(file_id, destination):
        destination.write_bytes(payload)

    target = download_pusht(tmp_path, downloader=good, sha256=hashlib.sha256(payload).hexdigest())
    assert target == tmp_path / S.ZIP_NAME and target.read_bytes() == payload
    assert sorted(p.name for p in tmp_path.iterdir()) == [S.ZIP_NAME]  # no temp file left


def test_checksum_failure_leaves_nothing(no_local_data):
    def corrupt(file_id, destination):
        assert file_id == S.GDRIVE_FILE_ID
        destination.write_bytes(b"an HTML error page")

    with pytest.raises(ValueError, match="sha256"):
        get_data_path(downloader=corrupt)
    assert list(no_local_data.iterdir()) == []


@pytest.mark.parametrize("interruption", [ConnectionError("link dropped"), KeyboardInterrupt()])
def test_interrupted_download_leaves_nothing_that_loads(no_local_data, interruption):
    def interrupted(file_id, destination):
        with open(destination, "wb") as f:
            f.write(b"PK\x03\x04 half a zip")
        raise interruption

    expected = ConnectionError if isinstance(interruption, Exception) else KeyboardInterrupt
    with pytest.raises(expected) as error:
        get_data_path(downloader=interrupted)
    if expected is ConnectionError:  # the offline message says where to put the file
        assert "Offline?" in str(error.value) and str(no_local_data.resolve()) in str(error.value)
    assert list(no_local_data.iterdir()) == []
    with pytest.raises(FileNotFoundError):
        get_data_path(download=False)


def test_download_of_the_real_zip_then_opens(no_local_data, zarr_zip):
    if S.sha256_of(zarr_zip) != S.ZIP_SHA256:
        pytest.skip(f"{zarr_zip} was packed from the directory store, not the published zip")

    def copy_real(file_id, destination):
        destination.write_bytes(zarr_zip.read_bytes())

    path = get_data_path(downloader=copy_real)
    assert path == no_local_data / S.ZIP_NAME
    assert open_pusht_zarr(path)["meta/episode_ends"][-1] == 25650
    assert get_data_path(downloader=pytest.fail) == path  # found next time, no second download


def test_a_download_says_what_how_big_and_where_before_it_starts(no_local_data, capsys):
    announced = []

    def fetch(file_id, destination):
        announced.append(capsys.readouterr().err)  # what was said before the first byte
        destination.write_bytes(b"not the zip")

    with pytest.raises(ValueError, match="sha256"):
        get_data_path(downloader=fetch)  # as the first training does
    line = announced[0]
    assert line.count("\n") == 1 and "Push-T demonstrations" in line and "Google Drive" in line
    assert f"{S.ZIP_BYTES / 1e6:.1f} MB" in line
    assert str((no_local_data / S.ZIP_NAME).resolve()) in line
    with pytest.raises(ValueError):
        download_pusht(no_local_data, downloader=fetch, say=None)
    assert announced[1] == ""  # say=None silences it


def test_a_failed_gdown_leaves_no_partial_file_and_says_why_in_one_line(tmp_path, monkeypatch):
    class FakeGdown:  # gdown 7 keeps a failed transfer's bytes beside the output
        @staticmethod
        def download(id, output, quiet):
            Path(f"{output}1a2b3c4d.gdown.part").write_bytes(b"half")
            raise RuntimeError("Download is incomplete\nThe received bytes are kept in ...")

    monkeypatch.setitem(sys.modules, "gdown", FakeGdown)
    with pytest.raises(ConnectionError, match="RuntimeError: Download is incomplete$"):
        S.gdown_download(S.GDRIVE_FILE_ID, tmp_path / "x.zip")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_gdown_is_imported_only_when_downloading():
    code = "import sys, dp_tutorial.dataset, dp_tutorial.store; assert 'gdown' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------- the command


def copy_of(zip_path: Path):
    """A fake downloader that copies a zip, recording each call."""
    def fetch(file_id, destination):
        fetch.calls += 1
        destination.write_bytes(zip_path.read_bytes())

    fetch.calls = 0
    return fetch


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, err
    return err


def test_the_command_fetches_into_a_folder_then_checks_and_next_time_only_checks(
        zarr_zip, tmp_path, monkeypatch, capsys):
    if S.sha256_of(zarr_zip) != S.ZIP_SHA256:
        pytest.skip(f"{zarr_zip} was packed from the directory store, not the published zip")
    monkeypatch.delenv(S.ENV_VAR, raising=False)
    folder, fetch = tmp_path / "new" / "data", copy_of(zarr_zip)
    assert S.main(["--data", str(folder)], downloader=fetch) == 0
    out = capsys.readouterr().out
    target = str((folder / S.ZIP_NAME).resolve())
    assert f"goes to {target}: {S.ZIP_BYTES:,} bytes, sha256 {S.ZIP_SHA256}" in out
    assert "matches the published zip" in out
    assert f"ok: {target}: 206 episodes, 25,650 frames" in out.splitlines()[-1]
    assert fetch.calls == 1 and sorted(p.name for p in folder.iterdir()) == [S.ZIP_NAME]
    assert S.main(["--data", str(folder)], downloader=fetch) == 0
    assert fetch.calls == 1 and "checking it, not downloading" in capsys.readouterr().out


def test_the_command_checks_the_real_store_in_either_form(data_root, zarr_zip, monkeypatch,
                                                          capsys):
    monkeypatch.setenv(S.ENV_VAR, str(data_root))
    assert S.main([], downloader=pytest.fail) == 0
    assert "ok:" in capsys.readouterr().out
    if S.sha256_of(zarr_zip) == S.ZIP_SHA256:
        assert S.main(["--data", str(zarr_zip), "--check-only"], downloader=pytest.fail) == 0
        out = capsys.readouterr().out
        assert "matches the published zip" in out and "206 episodes, 25,650 frames" in out


@pytest.mark.parametrize("how", ["--data", S.ENV_VAR, "data/"])
def test_a_store_already_there_is_checked_not_downloaded(tiny_dir, how, monkeypatch, capsys):
    monkeypatch.delenv(S.ENV_VAR, raising=False)
    monkeypatch.setattr(S, "DEFAULT_DATA_DIR", tiny_dir.parent / "unused")
    argv = ["--data", str(tiny_dir.parent)] if how == "--data" else []
    if how == S.ENV_VAR:
        monkeypatch.setenv(S.ENV_VAR, str(tiny_dir))
    elif how == "data/":
        monkeypatch.setattr(S, "DEFAULT_DATA_DIR", tiny_dir.parent)
    assert S.main(argv, downloader=pytest.fail) == 0
    out = capsys.readouterr().out
    assert f"found a Push-T store at {tiny_dir.resolve()}" in out and "not downloading" in out
    assert "no published sha256" in out  # a directory: checked by opening it
    assert f"{len(TINY_LENGTHS)} episodes, {sum(TINY_LENGTHS)} frames" in out


def test_offline_the_command_says_where_to_put_the_zip_in_one_line(tmp_path, monkeypatch,
                                                                   capsys):
    monkeypatch.delenv(S.ENV_VAR, raising=False)

    def offline(file_id, destination):
        raise ConnectionError("Failed to resolve 'drive.google.com'\n(a second line)")

    assert S.main(["--data", str(tmp_path)], downloader=offline) == 1
    err = one_error_line(capsys)
    for fact in ("Offline?", S.ZIP_NAME, f"{S.ZIP_BYTES:,} bytes", S.ZIP_SHA256,
                 str(tmp_path.resolve()), S.ENV_VAR, "drive.google.com"):
        assert fact in err
    assert list(tmp_path.iterdir()) == []
    assert S.main(["--data", str(tmp_path), "--check-only"], downloader=pytest.fail) == 1
    assert "nothing downloaded" in one_error_line(capsys)


def test_a_zip_of_the_wrong_sha256_is_reported_not_opened_nor_deleted(tmp_path, monkeypatch,
                                                                      capsys):
    monkeypatch.delenv(S.ENV_VAR, raising=False)
    placed = tmp_path / S.ZIP_NAME
    placed.write_bytes(b"a zip obtained elsewhere" * 100)
    assert S.main(["--data", str(tmp_path)], downloader=pytest.fail) == 1
    err = one_error_line(capsys)
    assert f"sha256 {S.sha256_of(placed)} (2,400 bytes), expected {S.ZIP_SHA256}" in err
    assert str(placed.resolve()) in err and placed.exists()  # the user's file: theirs to delete


def test_a_corrupt_download_fails_the_command_and_keeps_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv(S.ENV_VAR, raising=False)

    def html_page(file_id, destination):
        destination.write_text("<html>quota exceeded</html>")

    assert S.main(["--data", str(tmp_path)], downloader=html_page) == 1
    assert "nothing was kept" in one_error_line(capsys) and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("data", "message"), [
    ("", "--data is empty"),
    ("missing/pusht_cchi_v7_replay.zarr.zip", "does not exist"),
])
def test_the_command_refuses_a_bad_data_argument_in_one_line(tmp_path, data, message, capsys):
    path = str(tmp_path / data) if data else data
    assert S.main(["--data", path], downloader=pytest.fail) == 1
    assert message in one_error_line(capsys)


@pytest.mark.slow
def test_the_command_runs_as_a_module_without_a_traceback(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != S.ENV_VAR}
    done = subprocess.run([sys.executable, "-m", "dp_tutorial.store", "--data", str(tmp_path),
                           "--check-only"], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 1 and str(tmp_path.resolve()) in done.stdout
    assert done.stderr.startswith("error: --check-only") and done.stderr.count("\n") == 1


# ---------------------------------------------------------------- damaged stores


def test_a_missing_chunk_is_named_instead_of_read_as_zeros(tiny_dir):
    chunks = chunk_files(tiny_dir, "data/action")
    assert len(chunks) > 1
    chunks[1].unlink()
    with pytest.raises(ValueError, match="data/action lacks 1 of its .* chunks"):
        open_pusht_zarr(tiny_dir)


def test_a_garbage_chunk_is_one_line(tiny_dir):
    chunk_files(tiny_dir, "data/state")[0].write_bytes(b"\x00garbage" * 5)
    with pytest.raises(ValueError, match="cannot read data/state") as caught:
        PushTStateDataset(tiny_dir, pred_horizon=4, obs_horizon=2, action_horizon=2)
    assert "\n" not in str(caught.value)


def test_a_bit_flipped_zip_fails_its_checksum(tiny_zip):
    data = bytearray(tiny_zip.read_bytes())
    with zipfile.ZipFile(tiny_zip) as archive:
        member = max(archive.infolist(), key=lambda m: m.compress_size)
    offset = member.header_offset + 30 + len(member.filename) + len(member.extra) + 5
    data[offset] ^= 0xFF
    tiny_zip.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="fails its CRC check"):
        open_pusht_zarr(tiny_zip)




# ---------------------------------------------------------------- bad data, by array


@pytest.mark.parametrize(("key", "value", "message"), [
    ("data/action", np.zeros((30, 3), np.float32), r"data/action is float32 \(30, 3\)"),
    ("data/keypoint", np.zeros((30, 8, 2), np.float32), r"data/keypoint is float32 \(30, 8, 2\)"),
    ("data/state", np.zeros((30, 5), np.int64), r"data/state is int64 \(30, 5\)"),
    ("meta/episode_ends", np.array([6, 6, 18, 30]), "must increase strictly"),
])
def test_an_array_of_the_wrong_shape_or_dtype_is_named(tmp_path, key, value, message):
    path = tmp_path / "bad.zarr"
    root = zarr.open_group(str(path), mode="w")
    write_store(root, skip=(key,))
    put_array(root, key, value)
    with pytest.raises(ValueError, match=message) as caught:
        open_pusht_zarr(path)
    assert "a Push-T store holds" in str(caught.value) or "episode_ends" in str(caught.value)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
@pytest.mark.parametrize("key", ["data/action", "data/state", "data/keypoint"])
def test_non_finite_values_are_named_by_array_and_frame_before_training(tmp_path, key, bad):
    from synthetic import tiny_arrays

    path = tmp_path / "nan.zarr"
    root = zarr.open_group(str(path), mode="w")
    write_store(root, skip=(key,))
    value = tiny_arrays()[key].copy()
    value[13] = bad
    put_array(root, key, value, chunks=(4, *value.shape[1:]))
    with pytest.raises(ValueError, match=f"{key} holds {bad} at frame 13"):
        PushTStateDataset(path, 8, 2, 4, obs_type="keypoints")


@pytest.mark.slow
def test_a_garbage_chunk_prints_one_line_and_no_asyncio_pages(tiny_dir):
    chunk_files(tiny_dir, "data/action")[2].write_bytes(b"\x00garbage" * 50)
    code = ("import sys; from dp_tutorial.dataset import PushTStateDataset\n"
            "try:\n    PushTStateDataset(sys.argv[1], 8, 2, 4)\n"
            "except ValueError as e:\n    print('refused:', e)\n")
    done = subprocess.run([sys.executable, "-c", code, str(tiny_dir)], capture_output=True,
                          text=True, timeout=120)
    assert "refused:" in done.stdout and "cannot read data/action" in done.stdout
    assert "Task was destroyed" not in done.stderr and done.stderr.strip() == "", done.stderr


def test_an_empty_data_variable_is_an_error(monkeypatch):
    monkeypatch.setenv(S.ENV_VAR, "")  # set but empty: nothing is named, nothing downloads
    monkeypatch.setattr(S, "DEFAULT_DATA_DIR", Path("/nonexistent"))
    with pytest.raises(FileNotFoundError):
        get_data_path(download=False)
    with pytest.raises(FileNotFoundError, match="path is empty"):
        get_data_path("")
