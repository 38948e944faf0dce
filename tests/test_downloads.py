"""`hbvpr models fetch|list`, `hbvpr data fetch`, and `hbvpr demo` without ../shared, against a local HTTP mirror.

A real user has no ../shared: the demo fetches the authors' models and the Nordland sample from their
upstreams. Here a server on 127.0.0.1 serves ../shared (through the conftest fixtures) as that mirror.
"""

from __future__ import annotations

import functools
import hashlib
import shutil
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from hbvpr import catalog, downloads
from hbvpr.cli import main
from hbvpr.errors import HbvprError


class _QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, *args):  # keep the test output clean
        pass


@pytest.fixture
def serve():
    """Return a function folder -> base URL of an HTTP server on 127.0.0.1 serving that folder."""
    servers = []

    def start(folder: Path) -> str:
        handler = functools.partial(_QuietHandler, directory=str(folder))
        server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        servers.append(server)
        return f"http://127.0.0.1:{server.server_address[1]}/"

    yield start
    for server in servers:
        server.shutdown()
        server.server_close()


@pytest.fixture
def empty_env(tmp_path, monkeypatch):
    """Point HBVPR_MODELS, HBVPR_DATA and HBVPR_CACHE at empty folders (a user without ../shared)."""
    dirs = {k: tmp_path / k for k in ("models", "data", "cache")}
    for key, path in dirs.items():
        path.mkdir()
        monkeypatch.setenv(f"HBVPR_{key.upper()}", str(path))
    monkeypatch.delenv(downloads.MIRROR_ENV, raising=False)
    return dirs


def test_upstream_urls_are_the_authors_raw_files_at_pinned_commits():
    by_name = {d.rel_path: d for d in downloads.model_downloads()}
    assert sorted(by_name) == sorted(f"lce/{n}.tflite" for n in catalog.paper_model_names())
    hb = "https://raw.githubusercontent.com/bferrarini/Half-Binary-Depthwise-Separable-Module/"
    assert by_name["lce/HB12-FN.tflite"].url == (
        hb + "4329dc821a1a4d40ee63563657a31f791234870c/HB-DS/pretrained/RPI4/HB12-FN.tflite")
    assert by_name["lce/FloppyNet.tflite"].url == (
        "https://raw.githubusercontent.com/bferrarini/FloppyNet_TRO/329b3e7527b06105bb546db9b7c8a151742ccf8f/"
        "FloppyNet_TRO/TRO_pretrained/RPI4/floppyNet_places365.tflite")
    sample = downloads.dataset_downloads("nordland_sample")
    assert sum("/summer/" in d.rel_path for d in sample) == 86 and sum("/winter/" in d.rel_path for d in sample) == 33
    assert sample[0].url == hb + "4329dc821a1a4d40ee63563657a31f791234870c/HB-DS/datasets/nordland_sample/summer/17901.jpg"


def test_checksums_are_those_of_the_reference_files(models_dir, data_dir):
    for d in downloads.model_downloads():
        assert hashlib.sha256((models_dir / d.rel_path).read_bytes()).hexdigest() == d.sha256, d.rel_path
    sample = downloads.dataset_downloads("nordland_sample")
    on_disk = sorted(p.relative_to(data_dir).as_posix() for p in (data_dir / "nordland_sample").rglob("*.jpg"))
    assert sorted(d.rel_path for d in sample) == on_disk
    for d in sample:
        assert hashlib.sha256((data_dir / d.rel_path).read_bytes()).hexdigest() == d.sha256, d.rel_path


def test_models_fetch_from_local_http_server_installs_verified_files(empty_env, serve, models_dir, tmp_path, capsys):
    site = tmp_path / "site"  # --from takes the mirror root, as $HBVPR_MIRROR does: models/lce/<name>.tflite
    site.mkdir()
    (site / "models").symlink_to(models_dir)
    url = serve(site)
    assert main(["models", "fetch", "--from", url, "--quiet"]) == 0
    assert "7 fetched" in capsys.readouterr().out
    for d in downloads.model_downloads():
        installed = empty_env["models"] / d.rel_path
        assert hashlib.sha256(installed.read_bytes()).hexdigest() == d.sha256
    assert not list(empty_env["models"].rglob("*.tmp"))
    # a second run keeps the verified files; `models list` reports them
    assert main(["models", "fetch", "--from", url, "HB12-FN"]) == 0
    assert "0 fetched" in capsys.readouterr().out
    assert main(["models", "list"]) == 0
    out = capsys.readouterr().out
    assert "HB12-FN" in out and "ok (authors' sha256)" in out and "missing" not in out


def test_models_fetch_refuses_a_bad_checksum(empty_env, serve, models_dir, tmp_path, capsys):
    mirror = tmp_path / "mirror"
    (mirror / "models" / "lce").mkdir(parents=True)
    data = bytearray((models_dir / "lce" / "HB12-FN.tflite").read_bytes())
    data[1000] ^= 0x01  # one flipped bit
    (mirror / "models" / "lce" / "HB12-FN.tflite").write_bytes(bytes(data))
    url = serve(mirror)
    assert main(["models", "fetch", "--from", url, "HB12-FN"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hbvpr: error: sha256 mismatch for lce/HB12-FN.tflite from " + url + "models/lce/")
    assert "expected 5740991520d9a4957a353b5f3f8c3a8025b491d4cf7f68377aca3908de6e0f50" in err
    assert not (empty_env["models"] / "lce" / "HB12-FN.tflite").exists()
    assert not list(empty_env["models"].rglob("*.tmp")) and "Traceback" not in err
    # a file missing on the mirror and an unknown model name are clear errors too
    with pytest.raises(HbvprError, match=r"HTTP 404 .*a mirror holds models/lce/<name>.tflite and data/"):
        downloads.fetch_models(["FloppyNet"], mirror=url + "models", progress=False)
    with pytest.raises(HbvprError, match="did you mean 'HB12-FN'"):
        downloads.fetch_models(["HB12FN"], mirror=url)


def test_data_fetch_from_a_folder_mirror(empty_env, data_dir, capsys):
    assert main(["data", "fetch", "nordland_sample", "--from", str(data_dir), "--quiet"]) == 0
    assert "119 files fetched" in capsys.readouterr().out
    assert len(list((empty_env["data"] / "nordland_sample" / "winter").iterdir())) == 33
    assert main(["data"]) == 0
    out = capsys.readouterr().out
    assert "nordland_sample   installed" in out and "gardens_point     missing" in out


@pytest.mark.slow
def test_demo_without_shared_fetches_models_and_sample_from_the_mirror(empty_env, serve, models_dir, data_dir,
                                                                       tmp_path, monkeypatch, capsys):
    site = tmp_path / "site"  # the layout of ../shared: models/ and data/
    site.mkdir()
    (site / "models").symlink_to(models_dir)
    (site / "data").symlink_to(data_dir)
    monkeypatch.setenv(downloads.MIRROR_ENV, serve(site))
    assert main(["demo", "--method", "HB12-FN"]) == 0
    out = capsys.readouterr().out
    assert "fetching HB12-FN" in out and "fetching nordland_sample" in out
    row = next(line for line in out.splitlines() if line.startswith("HB12-FN ") and "BNN" in line)
    assert row.split()[3:6] == ["0.633", "0.917", "90.9"]
    assert (empty_env["models"] / "lce" / "HB12-FN.tflite").is_file()
    assert len(list((empty_env["data"] / "nordland_sample" / "summer").iterdir())) == 86
    shutil.rmtree(empty_env["cache"])


def test_from_and_hbvpr_mirror_take_the_same_root(empty_env, models_dir, data_dir, tmp_path, monkeypatch, capsys):
    site = tmp_path / "site"  # the layout of ../shared
    site.mkdir()
    (site / "models").symlink_to(models_dir)
    (site / "data").symlink_to(data_dir)
    assert main(["models", "fetch", "--from", str(site), "HB12-FN", "-q"]) == 0
    assert main(["data", "fetch", "--from", str(site), "-q"]) == 0
    assert "1 fetched from " + str(site / "models") in capsys.readouterr().out
    assert (empty_env["models"] / "lce" / "HB12-FN.tflite").is_file()
    assert len(list((empty_env["data"] / "nordland_sample" / "winter").iterdir())) == 33
    monkeypatch.setenv(downloads.MIRROR_ENV, str(site))
    assert downloads.mirror_from_env("models") == downloads.mirror_folder(str(site), "models") == str(site / "models")
    assert downloads.mirror_folder(str(models_dir), "models") == str(models_dir)  # the models folder itself
    assert downloads.mirror_folder("https://example.org/m/", "data") == "https://example.org/m/data"


def test_offline_error_names_the_mirror_and_its_layout(empty_env, tmp_path, capsys, monkeypatch):
    item = downloads.Download("lce/HB12-FN.tflite", (tmp_path / "absent.tflite").as_uri(), "0" * 64)
    with pytest.raises(HbvprError) as exc:  # the upstream URL itself fails: as offline
        downloads.install([item], tmp_path / "models", progress=False)
    msg = str(exc.value)
    assert "offline? set HBVPR_MIRROR=ROOT, or run `hbvpr models fetch --from ROOT` / `hbvpr data fetch" in msg
    assert "models/lce/<name>.tflite and data/nordland_sample/{summer,winter}/*.jpg" in msg


def test_known_model_not_installed_says_how_to_fetch(empty_env):
    with pytest.raises(HbvprError, match=r"model 'HB4-FN' is not installed .*run `hbvpr models fetch HB4-FN`"):
        catalog.resolve_model_file("HB4-FN")
    with pytest.raises(HbvprError, match=r"unknown model 'HB5-FN'"):
        catalog.resolve_model_file("HB5-FN")


def test_data_fetch_of_a_dataset_hbvpr_cannot_fetch_says_where_it_comes_from(empty_env, capsys):
    assert main(["data", "fetch", "nordland_64x32"]) == 2
    err = capsys.readouterr().err
    assert "dataset 'nordland_64x32' is not fetched by hbvpr: get it from TimQuelch/seqslam" in err
    assert str(empty_env["data"] / "nordland_64x32" / "summer") in err
