"""The distribution's metadata against the code: one version everywhere it is written down,
every package folder listed for the wheel, the license, and torch without an upper cap
(the wheel itself is built, installed and run by .ci/wheel)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import yaml
from msapr.config.extras import install_hint
from msapr.config.version import MSAPR_VERSION

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_version_has_one_source():
    assert PYPROJECT["project"]["dynamic"] == ["version"]
    attr = PYPROJECT["tool"]["setuptools"]["dynamic"]["version"]["attr"]
    assert attr == "msapr.config.version.MSAPR_VERSION"
    assert re.fullmatch(r"\d+\.\d+\.\d+", MSAPR_VERSION)


def test_citation_and_changelog_name_the_version():
    citation = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert citation["cff-version"] == "1.2.0"
    assert citation["version"] == MSAPR_VERSION
    assert citation["license"] == PYPROJECT["project"]["license"] == "Apache-2.0"
    paper = citation["preferred-citation"]
    assert [a["family-names"] for a in paper["authors"]] == ["Shavit", "Ferens", "Keller"]
    assert (paper["year"], paper["start"], paper["end"]) == (2021, 2733, 2742)
    changelog = (ROOT / "CHANGELOG.md").read_text()
    released = re.findall(r"^## \[(\d+\.\d+\.\d+)\] - (\d{4}-\d{2}-\d{2})$", changelog, re.M)
    assert released[0] == (MSAPR_VERSION, str(citation["date-released"]))
    assert changelog.index("## [Unreleased]") < changelog.index(f"## [{MSAPR_VERSION}]")


def test_license_is_the_apache_text():
    text = (ROOT / "LICENSE").read_text()
    assert text.split()[:4] == ["Apache", "License", "Version", "2.0,"]
    assert "END OF TERMS AND CONDITIONS" in text
    assert PYPROJECT["project"]["license-files"] == ["LICENSE"]


def test_every_package_folder_is_in_the_wheel_list():
    tool = PYPROJECT["tool"]["setuptools"]
    found = set()
    for package, folder in tool["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((package, *rel)))
    assert found == set(tool["packages"])


def test_torch_has_no_upper_cap():
    (torch,) = [d for d in PYPROJECT["project"]["dependencies"] if re.match(r"torch\b", d)]
    assert "<" not in torch and "==" not in torch


def test_install_hint_names_the_clone_and_the_published_form():
    hint = install_hint("s3")
    assert 'pip install -e ".[s3]"' in hint and 'pip install "msapr[s3]"' in hint
