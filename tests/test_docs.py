"""The documentation site builds with ``mkdocs build --strict``: a broken link, a missing
anchor or a page missing from the nav fails here. Its reference pages are generated while it
builds (``scripts/docs_pages.py``): from the CLI's parser, the service's OpenAPI document and
the config's schema, so they cannot lag the code."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parent.parent


def _docs_pages() -> ModuleType:
    spec = importlib.util.spec_from_file_location("docs_pages", ROOT / "scripts" / "docs_pages.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_site_builds_strictly_with_its_generated_references(tmp_path):
    site = tmp_path / "site"
    done = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    assert "WARNING" not in done.stderr
    cli = (site / "reference" / "cli.html").read_text()
    assert "shepherd report" in cli and "shepherd guide eval" in cli
    api = (site / "reference" / "api.html").read_text()
    assert "POST /jobs" in api and "GET /jobs/{job_id}" in api
    settings = (site / "reference" / "settings.html").read_text()
    assert "td3.gamma" in settings and "supervisor.estimator=risk" in settings
    assert (site / "reference" / "packages" / "agent.html").is_file()
    assert (site / "results" / "figures" / "pickandplace-figure1.png").is_file()
    assert not (site / "grids" / "fetch-300k").exists()  # the stored runs stay out of the site


def test_every_command_and_endpoint_is_in_the_references():
    pages = _docs_pages()
    from clients.cli import build_parser

    cli = pages.cli_reference()
    names = [name for name, _ in pages._subcommands(build_parser())]
    assert "report" in names and "train" in names
    for name in names:
        assert f"## `shepherd {name}`" in cli
    import supervisor.estimators  # noqa: F401
    from service.rest import create_app
    from service.settings import ServiceSettings

    api = pages.api_reference()
    doc = create_app(ServiceSettings.build(data_dir="unused", token="unused")).openapi()
    for path, ops in doc["paths"].items():
        for method in ops:
            assert f"### `{method.upper()} {path}`" in api


def test_links_out_of_docs_go_to_the_package_pages_or_become_text():
    rewrite = _docs_pages().rewrite_links
    page = "guide/tasks.md"
    text = "[c](../../controllers/README.md#adding-a-task) [t](../../tests/x.py) [r](../results/push.md)"
    assert rewrite(text, f"docs/{page}", page) == (
        "[c](../reference/packages/controllers.md#adding-a-task) t [r](../results/push.md)"
    )
    # a package README's own links, as its generated page is placed
    readme = "[rest](rest/README.md) [home](../README.md) [grids](../docs/grids/README.md)"
    assert rewrite(readme, "service/README.md", "reference/packages/service.md") == (
        "[rest](service-rest.md) [home](../../index.md) [grids](../../grids/README.md)"
    )
