"""The README is a user's guide that starts with the two commands; every docs page is linked and exists."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
FIRST = ("bash tools/setup.sh && .venv/bin/python tools/quickstart.py",
         "bash tools/setup.sh && .venv/bin/python -m pytest -q -n 2 --dist loadfile")


def test_the_two_fresh_machine_commands_come_first_and_ci_runs_the_second():
    lines = README.splitlines()
    assert lines[0].startswith("# ") and lines[2] == "```bash"
    assert [ln.split("  #")[0].strip() for ln in lines[3:5]] == list(FIRST)
    assert FIRST[1] in (ROOT / ".ci" / "run").read_text()


def test_the_readme_is_short_and_every_docs_page_is_linked_from_it():
    assert len(README.splitlines()) <= 250
    linked = set(re.findall(r"\]\((docs/[^)#]+)", README))
    for link in linked:
        assert (ROOT / link).exists(), link
    pages = {p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").glob("*.md")} | {"docs/runs/README.md"}
    assert pages <= linked, sorted(pages - linked)


def test_links_between_docs_pages_resolve():
    for page in (ROOT / "docs").rglob("*.md"):
        for link in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", page.read_text()):
            assert (page.parent / link).exists(), (page.name, link)


def test_no_result_figure_in_config_default_or_preset_comments():
    """Configs and defaults name the doc that holds a measurement instead of restating it."""
    figure = re.compile(r"#.*(mIoU|IoU|STQ|\bAQ\b|things|Welch).*\d+\.\d")
    files = [*(ROOT / "configs").rglob("*.yaml"), ROOT / "sgetaichi" / "models" / "defaults.py",
             ROOT / "sgetaichi" / "models" / "presets.py", ROOT / "sgetaichi" / "data" / "synthetic" / "presets.py"]
    for path in files:
        for n, line in enumerate(path.read_text().splitlines(), 1):
            assert not figure.search(line), f"{path.relative_to(ROOT)}:{n}: {line.strip()}"


RUNS = ROOT / "docs" / "runs"


def test_every_stored_run_is_indexed_and_every_indexed_run_is_stored():
    index = (RUNS / "README.md").read_text()
    indexed = {}
    for row in index.splitlines():
        m = re.match(r"\| `([^`]+)` \| ((?:`\.[^`]+` ?)+) \|", row)
        if m:
            indexed[m.group(1)] = set(re.findall(r"`(\.[^`]+)`", m.group(2)))
    stored = {}
    for p in RUNS.rglob("*"):
        if p.is_file() and p != RUNS / "README.md":
            rel = p.relative_to(RUNS).as_posix()
            stem, ext = rel.split(".", 1)
            stored.setdefault(stem, set()).add("." + ext)
    assert indexed == stored


def _table_row(page, label):
    """The cells of the docs table row whose first cell is ``label`` (bold marks stripped)."""
    for line in (ROOT / "docs" / page).read_text().splitlines():
        cells = [c.strip().strip("*").strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and cells[0] == label:
            return cells
    raise AssertionError(f"no row {label!r} in docs/{page}")


def _mean_and_range(paths, key):
    import json

    values = [100.0 * json.loads((RUNS / p).read_text())[key] for p in paths]
    return sum(values) / len(values), max(values) - min(values)


KEYS = ("mIoU", "mIoU_things", "mIoU_stuff", "IoU", "STQ", "AQ", "STQ_1", "AQ_1")


def _check_row(cells, paths, digits):
    for cell, key, d in zip(cells[1:], KEYS, digits):
        mean, spread = _mean_and_range(paths, key)
        shown = re.match(r"([\d.]+) \(([\d.]+)\)", cell)
        assert shown, (key, cell)
        assert float(shown.group(1)) == round(mean, d), (key, cell, mean)
        # a range is max - min of the seeds' figures, unrounded or as the table rounds them
        import json

        rounded = [round(100.0 * json.loads((RUNS / p).read_text())[key], d) for p in paths]
        assert float(shown.group(2)) in (round(spread, d), round(max(rounded) - min(rounded), d)), (key, cell, spread)


def test_the_recipe_table_mean_is_the_mean_of_its_seed_jsons():
    """recipe_history.md: the shipped recipe's mean of seeds 0-2 (voxel head) re-derived from the JSONs."""
    cells = _table_row("recipe_history.md", "mean (range)")    # the first table's mean row
    _check_row(cells, [f"levers/vh_img384s{s}.results.json" for s in range(3)], (1, 1, 1, 1, 1, 2, 1, 2))


def test_the_sge_schedule_mean_is_the_mean_of_its_seed_jsons():
    cells = _table_row("results_sge.md", "SGE, `cpu_tiny_sge.yaml`, 256x112, mean of seeds 0-2 (range)")
    _check_row(cells, [f"recipe/sgelc{s}.results.json" for s in range(3)], (1, 1, 1, 1, 1, 2, 1, 1))


def test_the_model_table_matches_the_shipped_results():
    import json

    for name in ("cpu_tiny", "cpu_tiny_sge"):
        res = json.loads((ROOT / "checkpoints" / f"{name}.results.json").read_text())
        row = next(line for line in README.splitlines() if line.startswith(f"| `{name}.pth`"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        for cell, key, d in zip(cells[3:11], KEYS, (1, 1, 1, 1, 1, 2, 1, 2)):
            assert float(cell) == round(100 * res[key], d), (name, key, cell)
