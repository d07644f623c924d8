"""Versioned task ids: unversioned names resolve to the latest version, old
versions stay constructible, and every version has its CHANGELOG.md line."""

import re
from pathlib import Path

import pytest

import mamujoco_tasks as mt
from mamujoco_tasks import registry

CHANGELOG = Path(__file__).resolve().parent.parent / "CHANGELOG.md"


def _versions(base: str) -> list[int]:
    return sorted(int(t.rpartition("-v")[2]) for t in registry.TASKS if t.rpartition("-v")[0] == base)


def test_navigation_3_resolves_to_its_latest_version():
    latest = max(_versions("navigation-3"))
    assert registry.resolve("navigation-3") == f"navigation-3-v{latest}"
    assert mt.make("navigation-3").num_agents == 3


def test_navigation_3_v0_is_constructible():
    env = mt.make("navigation-3-v0")
    assert env.num_agents == 3 and env.config.num_robots == 3
    assert registry.resolve("navigation-3-v0") == "navigation-3-v0"


def test_every_alias_points_at_the_highest_version():
    for base, tid in registry.ALIASES.items():
        assert tid == f"{base}-v{max(_versions(base))}", base


@pytest.mark.parametrize("family", sorted({t.split("-")[0] for t in registry.TASKS}))
def test_every_version_has_a_changelog_line(family):
    text = CHANGELOG.read_text()
    versions = {int(t.rpartition("-v")[2]) for t in registry.TASKS if t.split("-")[0] == family}
    for v in sorted(versions):
        # e.g. "- `navigation-N-v0` (N = 2..15): ..."
        assert re.search(rf"^- `{family}-[^`]*-v{v}`", text, re.M), (
            f"CHANGELOG.md has no line for {family} v{v}: a new version gets one (see the rule there)"
        )
