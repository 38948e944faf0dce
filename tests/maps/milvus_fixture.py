"""A session fixture: the real Milvus server from the ``milvus`` PyPI package, embedded, on loopback ports.

``milvus_server`` starts it once per test session in a temporary directory (binaries unpacked there,
ports chosen free by the package, every component advertised on 127.0.0.1), with authorization on: the
tests reach it as user ``hbvpr_fleet`` whose password ``SECRET`` is a recognisable string, so a test can
grep every output for it. The fixture sets ``HBVPR_MILVUS_TOKEN`` for the session (subprocesses inherit
it), stops the server afterwards and removes its folder. It skips (with the reason) only when the
package is not installed or the server does not start on this machine.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field

import pytest

SECRET = "hbvprT0kenZq7Xw"  # the test user's password: must appear in no output
USER = "hbvpr_fleet"
COMPONENTS = ("rootCoord", "proxy", "queryCoord", "queryNode", "indexNode", "dataCoord", "dataNode")


@dataclass
class MilvusServer:
    """A running embedded server: ``uri`` (http://127.0.0.1:PORT), ``token`` (user:password), ``start_s``."""

    uri: str
    token: str = field(repr=False)
    start_s: float


def _start(base_dir):
    from milvus import MilvusServer as Embedded, MilvusServerConfig

    server = Embedded(MilvusServerConfig())
    server.set_base_dir(str(base_dir))
    server.config.set("authorization_enabled", True)
    for name in COMPONENTS:
        server.config.set(f"{name}.ip", "127.0.0.1")
    server.start()
    return server


def _add_user(uri: str) -> str:
    from pymilvus import MilvusClient

    root = MilvusClient(uri=uri, token="root:Milvus", timeout=60)
    root.create_user(user_name=USER, password=SECRET)
    root.grant_role(user_name=USER, role_name="admin")
    root.close()
    return f"{USER}:{SECRET}"


@pytest.fixture(scope="session")
def milvus_server(tmp_path_factory):
    """The embedded Milvus server (see the module docstring); HBVPR_MILVUS_TOKEN set while it runs."""
    pytest.importorskip("milvus", reason="the embedded Milvus server needs pip install 'hbvpr[milvus]'")
    pytest.importorskip("pymilvus", reason="pip install 'hbvpr[milvus]'")
    base = tmp_path_factory.mktemp("milvus")
    t0 = time.perf_counter()
    try:
        server = _start(base)
    except (OSError, RuntimeError, TimeoutError) as exc:
        pytest.skip(f"the embedded Milvus server did not start on this machine: {exc} (logs: {base}/logs)")
    start_s = time.perf_counter() - t0
    previous = os.environ.get("HBVPR_MILVUS_TOKEN")
    try:
        uri = f"http://127.0.0.1:{server.listen_port}"
        os.environ["HBVPR_MILVUS_TOKEN"] = _add_user(uri)
        print(f"\nembedded Milvus started in {start_s:.1f} s at {uri}")
        yield MilvusServer(uri, os.environ["HBVPR_MILVUS_TOKEN"], start_s)
    finally:
        server.stop()
        shutil.rmtree(base, ignore_errors=True)  # ~0.5 GB: the unpacked server and its data
        if previous is None:
            os.environ.pop("HBVPR_MILVUS_TOKEN", None)
        else:
            os.environ["HBVPR_MILVUS_TOKEN"] = previous
