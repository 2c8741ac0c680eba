"""The documents' results tables are the files the notebooks wrote (``hfrl.readme_tables``): README.md and every
``docs/results/*.md`` page. Copied blocks equal their ``figures/`` file, every results table names its source, and
the tables made by hand from CSV files carry those files' numbers (and the paper's, from ``hfrl.paper``)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from hfrl import readme_tables

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RESULTS = ROOT / "docs" / "results"
NOTEBOOKS = sorted(p.stem for p in (ROOT / "notebooks").glob("0*.py"))


def _table_after(marker_prefix: str, doc: Path = README):
    """The rows (lists of stripped cells) of the table in ``doc`` right below the marker line starting so."""
    lines = doc.read_text(encoding="utf-8").split("\n")
    i = next(i for i, s in enumerate(lines) if s.startswith(marker_prefix))
    rows = []
    for s in lines[i + 1:]:
        if not s.startswith("|"):
            break
        rows.append([c.strip() for c in s.strip().strip("|").split("|")])
    return rows[0], rows[2:]  # header, body (without the |---| line)


def _csv(name):
    with open(ROOT / "figures" / name, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _blocks(doc: Path):
    return readme_tables.copied_blocks(doc.read_text(encoding="utf-8").split("\n"))


def test_every_notebook_has_a_results_page_and_every_page_is_checked():
    assert NOTEBOOKS and [p.stem for p in sorted(RESULTS.glob("*.md"))] == NOTEBOOKS
    assert readme_tables.documents() == [README, *sorted(RESULTS.glob("*.md"))]


def test_documents_agree_with_the_figure_files():
    assert readme_tables.check_all() == []
    # checked blocks at all (a check of nothing would pass too): the README's headline table is derived from the
    # files (test_paper_vs_ours_table_…), the notebooks' pages copy them
    assert "<!-- derived from figures/03_table3_case1_cpu.md" in README.read_text(encoding="utf-8")
    assert sum(len(_blocks(p)) for p in RESULTS.glob("*.md")) >= 20
    for name in ("02_gs_ablation", "03_arch_comparison", "04_heatmaps", "06_critic_ablation", "07_headroom",
                 "08_finetune"):
        assert _blocks(RESULTS / f"{name}.md"), name


def test_check_reports_a_changed_digit_an_unmarked_table_and_a_missing_file(tmp_path):
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "t.md").write_text("| a | b |\n|---|---|\n| x | 0.1234 |\n", encoding="utf-8")
    good = ("# r\n\n## Results\n\n<!-- copied from figures/t.md -->\n| a | b |\n|---|---|\n| x | 0.1234 |\n\n"
            "## Reproduction notes\n")
    readme = tmp_path / "README.md"
    readme.write_text(good, encoding="utf-8")
    assert readme_tables.check(readme, tmp_path) == []
    readme.write_text(good.replace("0.1234", "0.1235"), encoding="utf-8")
    assert ["differs from figures/t.md" in p for p in readme_tables.check(readme, tmp_path)] == [True]
    readme.write_text(good.replace("<!-- copied from figures/t.md -->\n", ""), encoding="utf-8")
    assert ["without a 'copied from'" in p for p in readme_tables.check(readme, tmp_path)] == [True]
    readme.write_text(good.replace("t.md", "gone.md"), encoding="utf-8")
    assert ["gone.md does not exist" in p for p in readme_tables.check(readme, tmp_path)] == [True]
    # a table outside the results part needs no marker: before it, and after the next '## ' heading
    readme.write_text("# r\n\n| a |\n|---|\n| 1 |\n\n" + good + "\n| b |\n|---|\n| 2 |\n", encoding="utf-8")
    assert readme_tables.check(readme, tmp_path) == []
    readme.write_text("# r\n\n| a |\n|---|\n| 1 |\n", encoding="utf-8")
    assert ["no '## Results' section" in p for p in readme_tables.check(readme, tmp_path)] == [True]


def test_a_results_page_is_checked_as_a_whole_and_by_check_all(tmp_path):
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "t.md").write_text("| a |\n|---|\n| 1 |\n", encoding="utf-8")
    (tmp_path / "README.md").write_text("## Results\n\n<!-- copied from figures/t.md -->\n| a |\n|---|\n| 1 |\n",
                                        encoding="utf-8")
    pages = tmp_path / "docs" / "results"
    pages.mkdir(parents=True)
    page = pages / "01_x.md"
    page.write_text("# page\n\n<!-- copied from figures/t.md -->\n| a |\n|---|\n| 1 |\n\n| b |\n|---|\n| 2 |\n",
                    encoding="utf-8")
    assert readme_tables.documents(tmp_path) == [tmp_path / "README.md", page]
    problems = readme_tables.check_all(tmp_path)
    assert problems == ["docs/results/01_x.md line 8: a results table without a 'copied from' or 'derived from' "
                        "marker on the line above"]
    page.write_text("# page\n\n<!-- copied from figures/t.md -->\n| a |\n|---|\n| 2 |\n", encoding="utf-8")
    assert ["docs/results/01_x.md line 3: the block below differs from figures/t.md" in p
            for p in readme_tables.check_all(tmp_path)] == [True]
    assert readme_tables.write_all(tmp_path) == 1 and readme_tables.check_all(tmp_path) == []


def test_write_copies_the_files_text_again(tmp_path):
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "t.md").write_text("| a |\n|---|\n| 2 |\n| 3 |\n", encoding="utf-8")
    readme = tmp_path / "README.md"
    readme.write_text("## Results\n\n<!-- copied from figures/t.md -->\n| a |\n|---|\n| 1 |\n\nprose\n",
                      encoding="utf-8")
    assert readme_tables.write(readme, tmp_path) == 1
    assert readme.read_text(encoding="utf-8") == ("## Results\n\n<!-- copied from figures/t.md -->\n"
                                                  "| a |\n|---|\n| 2 |\n| 3 |\n\nprose\n")
    assert readme_tables.write(readme, tmp_path) == 0 and readme_tables.check(readme, tmp_path) == []
    # a file with a blank line would not read back as one block, and a missing file is named: nothing is written
    before = readme.read_text(encoding="utf-8")
    (tmp_path / "figures" / "t.md").write_text("| a |\n|---|\n\n| 2 |\n", encoding="utf-8")
    with pytest.raises(ValueError, match="t.md has a blank line"):
        readme_tables.write(readme, tmp_path)
    readme.write_text(before.replace("t.md", "gone.md"), encoding="utf-8")
    with pytest.raises(ValueError, match="gone.md does not exist"):
        readme_tables.write(readme, tmp_path)
    with pytest.raises(ValueError, match="gone.md does not exist"):
        readme_tables.write_all(tmp_path)
    assert readme.read_text(encoding="utf-8") == before.replace("t.md", "gone.md")


def test_readme_tables_imports_no_torch():
    import subprocess
    import sys

    code = "import sys, hfrl.readme_tables; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "False"


def test_handover_table_is_the_csv_column():
    header, body = _table_after("<!-- derived from figures/03_handover_case1_cpu.csv",
                                RESULTS / "03_arch_comparison.md")
    ks = [int(h.split()[-1]) if h.startswith("k =") else int(h.split()[0]) for h in header[1:]]
    value = {(r["policy"], int(r["k"])): float(r["minus_lqr_mean"]) for r in _csv("03_handover_case1_cpu.csv")}
    assert [row[0] for row in body] == list(dict.fromkeys(p for p, _ in value))
    for row in body:
        assert row[1:] == [f"{value[(row[0], k)]:.4f}" for k in ks], row[0]


def test_param_counts_table_is_the_csv_file():
    _, body = _table_after("<!-- derived from figures/05_param_counts.csv", RESULTS / "05_networks.md")
    rows = {r["encoder"].split()[0]: r for r in _csv("05_param_counts.csv")}
    assert [row[0].split()[0].lower() for row in body] == list(rows)
    for row in body:
        r = rows[row[0].split()[0].lower()]
        assert row[1:4] == [f"{int(r[k]):,}" for k in ("trainable", "non_trainable", "total")], row[0]
        if r["paper_total"]:
            assert row[4] == f"{int(r['paper_total']):,}", row[0]
            assert row[5].replace("−", "-").split()[0] == f"{int(r['difference']):,}", row[0]


def test_finetune_cases_2_3_table_is_the_csv_files():
    header, body = _table_after("<!-- derived from figures/08_lqr_paired_counts_case2_cpu.csv",
                                RESULTS / "08_finetune.md")
    assert header[1] == "case 2: worse / level / better" and header[4] == "case 3: worse / level / better"
    counts = {c: {r["policy"]: r for r in _csv(f"08_lqr_paired_counts_case{c}_cpu.csv")} for c in (2, 3)}
    tables = {c: {r["policy"]: r for r in _csv(f"08_table_case{c}_cpu.csv")} for c in (2, 3)}
    rows = {row[0]: row[1:] for row in body}
    assert set(rows) == set(counts[2]) | {"lqr", "uncontrolled"}
    for policy, cells in rows.items():
        for c, (cnt, gap, test) in zip((2, 3), (cells[0:3], cells[3:6])):
            t = tables[c][policy.replace(" (RL)", "")]
            assert test == f"{float(t['test_mean']):.4f}", (policy, c)
            if policy in counts[c]:
                r = counts[c][policy]
                assert cnt == f"{r['worse']} / {r['level']} / {r['better']}", (policy, c)
                assert gap == f"{float(r['mean_gap']):+.4f}", (policy, c)
            else:
                assert cnt == gap == "", (policy, c)


def test_paper_vs_ours_table_carries_the_files_and_the_papers_numbers():
    """The headline table is written by hand; its numbers must still be the files' and hfrl.paper's, for both our
    algorithms."""
    from hfrl.paper import TABLE3

    _, body = _table_after("<!-- derived from figures/03_table3_case1_cpu.md")
    rows = {r[0]: (r[1], r[2], r[3]) for r in body}

    def fmt(v, d):  # README's tables of prose use the minus sign, not the hyphen
        return f"{v:.{d}f}".replace("-", "−")

    tables = [{r["policy"]: r for r in _csv(name)}
              for name in ("03_table3_case1_cpu_paper-algorithm.csv", "03_table3_case1_cpu.csv")]
    t8 = {r["policy"]: r for r in _csv("08_table_case1_cpu.csv")}
    n8 = {r["policy"]: r for r in _csv("08_lqr_paired_counts_case1_cpu.csv")}
    enc = ("mlp", "fourier", "kan")
    row = next(v for k, v in rows.items() if k.startswith("final eval, MLP / Fourier / KAN"))
    assert row[0] == " / ".join(fmt(TABLE3[(e, 2)][3], 2) for e in enc)
    for col, t3 in enumerate(tables, start=1):
        assert row[col] == " / ".join(fmt(float(t3[f"{e}-tqc"]["final_eval"]), 2) for e in enc)
        for e, name in zip(enc, ("MLP", "Fourier", "KAN")):
            r = t3[f"{e}-tqc"]
            assert rows[f"test range, {name}"][col] == f"[{fmt(float(r['test_min']), 2)}, {fmt(float(r['test_max']), 2)}]"
        assert rows["test mean, MLP / Fourier / KAN"][col].startswith(
            " / ".join(fmt(float(t3[f"{e}-tqc"]["test_mean"]), 4) for e in enc) + " ")
        assert rows["LQR / uncontrolled / concat"][col].startswith(
            f"{fmt(float(t3['lqr']['test_mean']), 4)} / {fmt(float(t3['uncontrolled']['test_mean']), 2)}"
            f" / {fmt(float(t3['concat-tqc']['test_mean']), 4)} ")
    for e, name in zip(enc, ("MLP", "Fourier", "KAN")):
        assert rows[f"test range, {name}"][0] == f"[{fmt(TABLE3[(e, 2)][5], 2)}, {fmt(TABLE3[(e, 2)][6], 2)}]"
    times = " / ".join(f"{float(tables[0][f'{e}-tqc']['time_s']) / 60 / 2:.1f}" for e in enc)
    assert rows["training time per run"][1].startswith(times + " min")
    ours = next(v for k, v in rows.items() if k.startswith("beyond the paper: fine-tuned"))[2]
    names = ("mlp", "fourier", "kan", "concat")
    assert " / ".join(fmt(float(t8[f"{p} + fine-tune"]["test_mean"]), 4) for p in names) in ours
    assert f"{' / '.join(n8[f'{p} + fine-tune']['better'] for p in names)} μ" in ours

def test_reproduction_lists_exactly_the_fields_the_extended_algorithm_changes():
    """docs/reproduction.md's table of the two algorithms' differences at the cpu profile names every field in
    which the resolved configs differ, and no other, with both values."""
    from hfrl.experiments.profiles import algorithm_differences

    lines = (ROOT / "docs" / "reproduction.md").read_text().splitlines()
    start = lines.index("<!-- algorithm differences: cpu, case 1 -->") + 3
    rows = {}
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0].strip("`")] = (cells[1], cells[2])
    from hfrl.agents import HyperConfig

    diff = algorithm_differences("cpu")
    assert set(rows) == set(diff)
    for field, values in diff.items():  # an agent_kwargs entry the paper algorithm leaves unset is HyperConfig's default
        shown = [str(getattr(HyperConfig(), field.split(".", 1)[1]) if v is None else v) for v in values]
        assert list(rows[field]) == shown, (field, rows[field], shown)


def test_paper_scale_table_carries_the_files_and_the_papers_numbers():
    """README's table of the paper-scale CPU run is written by hand; its numbers must be notebook 03's file at the
    paper profile and the paper's Tables 2 and 3 (GS 2, MLP)."""
    from hfrl.paper import TABLE2, TABLE3

    _, body = _table_after("<!-- derived from figures/03_table3_case1_paper.csv")
    rows = {r[0]: r[1:] for r in body}
    t = {r["policy"]: r for r in _csv("03_table3_case1_paper.csv")}

    def fmt(v, d):
        return f"{float(v):.{d}f}".replace("-", "−")

    ours, t2, t3 = (len(next(iter(rows.values()))) - 1, 0, 1)
    assert rows["final eval"][t2] == fmt(TABLE2[2][3], 2) and rows["final eval"][t3] == fmt(TABLE3[("mlp", 2)][3], 2)
    assert rows["final eval"][ours] == fmt(t["mlp-tqc"]["final_eval"], 2)
    for col, paper in ((t2, TABLE2[2]), (t3, TABLE3[("mlp", 2)])):
        assert rows["test range"][col] == f"[{fmt(paper[5], 2)}, {fmt(paper[6], 2)}]"
    assert rows["test range"][ours] == f"[{fmt(t['mlp-tqc']['test_min'], 2)}, {fmt(t['mlp-tqc']['test_max'], 2)}]"
    assert rows["test mean"][ours].startswith(fmt(t["mlp-tqc"]["test_mean"], 4))
    assert rows["LQR / uncontrolled, same test"][ours] == (f"{fmt(t['lqr']['test_mean'], 4)} / "
                                                           f"{fmt(t['uncontrolled']['test_mean'], 2)}")
    assert rows["training time"][t2].startswith(TABLE2[2][0].replace("m ", " min ").rstrip("s") + " s")
    hours = float(t["mlp-tqc"]["time_s"]) / 3600
    assert rows["training time"][ours].startswith(f"{int(hours)} h {round((hours % 1) * 60):02d} min")
