"""The README cannot rot: every ```python block runs against a real service (uvicorn and a
Zenoh peer on loopback, the bundled models), and its provenance block is what the bundled
checkpoints' sidecars record."""

from __future__ import annotations

import contextlib
import io
import re
from collections.abc import Iterator

import pytest

from sqpd.models.provenance import provenance_block, readme_block
from sqpd.service.settings import Settings
from tests.helpers import BUNDLED_WEIGHTS, REPO_ROOT
from tests.service.helpers import ServiceProcess, free_port

README = REPO_ROOT / "README.md"
#: The addresses the README's examples use (``sqpd serve``'s defaults).
README_URL = "http://127.0.0.1:8000"
README_ZENOH = "tcp/127.0.0.1:7447"


def python_blocks(text: str) -> list[str]:
    """The bodies of the fenced ```python blocks of a markdown text."""
    return re.findall(r"^```python\n(.*?)^```$", text, flags=re.MULTILINE | re.DOTALL)


@pytest.fixture(scope="module")
def service() -> Iterator[tuple[ServiceProcess, str]]:
    zenoh = f"tcp/127.0.0.1:{free_port()}"
    process = ServiceProcess(Settings(port=free_port(), zenoh_listen=[zenoh])).start()
    try:
        yield process.wait(), zenoh
    finally:
        process.stop()


def test_the_readme_has_http_and_zenoh_examples() -> None:
    blocks = python_blocks(README.read_text())
    assert any(README_URL in block for block in blocks)
    assert any(README_ZENOH in block for block in blocks)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("index", range(len(python_blocks(README.read_text()))))
def test_readme_python_block_runs(service: tuple[ServiceProcess, str], index: int) -> None:
    process, zenoh = service
    block = python_blocks(README.read_text())[index]
    code = block.replace(README_URL, process.url).replace(README_ZENOH, zenoh)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, f"README.md python block {index}", "exec"), {"__name__": "__main__"})
    printed = out.getvalue()
    assert printed.strip(), "the example printed nothing"
    assert "Traceback" not in printed


def test_readme_provenance_is_what_the_sidecars_record() -> None:
    assert readme_block(README) == provenance_block(BUNDLED_WEIGHTS), (
        "README.md's provenance block differs from the sidecars: run "
        "`sqpd models provenance --update README.md`"
    )
