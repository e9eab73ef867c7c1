"""docs/SUPPORT.md is exactly what scripts/support_table.py prints from the test cases."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_support_md_is_the_generated_table(load_script):
    expected = load_script("support_table").table()
    actual = (ROOT / "docs" / "SUPPORT.md").read_text(encoding="utf-8")
    assert actual == expected, "docs/SUPPORT.md is stale: run python scripts/support_table.py --write docs/SUPPORT.md"


def test_every_case_has_a_row_and_every_refusal_names_an_alternative(load_script):
    module = load_script("support_table")
    families = module.load_families()
    text = module.table()
    assert all(f"`{c.name}`" in text for c in [*families.CASES, *families.REFUSALS])
    assert all(r.reason and r.instead and f"Instead: {r.instead}" in text for r in families.REFUSALS)
    adapters = module.load_adapters()
    assert all(f"`{c.name}`" in text for c in [*adapters.CASES, *adapters.REFUSALS])
    assert all(f"Instead: {r.instead}" in text for r in adapters.REFUSALS)
