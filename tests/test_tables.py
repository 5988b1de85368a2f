"""The one table type renders the same rows as markdown, CSV and a terminal table."""

from rich.console import Console

from hwattack import evaluation
from hwattack.tables import Column, Table, text


def test_markdown_aligns_names_left_numbers_right_and_csv_keeps_raw_values():
    table = Table([text("attack"), Column("dev", "mean |dev| (m)")], [{"attack": "none", "dev": 0.123456}, {"attack": "beacon", "dev": 1234.5}],
                  title="two cells", legend="dev: mean absolute deviation")
    assert table.markdown() == ("two cells\n\n| attack | mean |dev| (m) |\n|---|---:|\n| none | 0.123 |\n| beacon | 1234 |\n\n"
                                "dev: mean absolute deviation\n")
    assert table.csv().splitlines() == ["attack,dev", "none,0.123456", "beacon,1234.5"]


def test_the_terminal_table_draws_a_rule_between_groups():
    rows = [evaluation.CellSummary("d1", a, 1, 0.1, 0.2, 0.3, 0.0) for a in ("none", "none", "beacon")]
    console = Console(width=120, record=True)
    console.print(evaluation.to_rich_table(rows, title="cells"))
    lines = console.export_text().splitlines()
    rules = [line for line in lines if set(line.strip()) <= set("─├┤┼│ ") and "─" in line]
    assert len(rules) == 1  # between the none and the beacon rows only
    assert evaluation.to_csv(rows).splitlines()[0] == "attacker,defender,episodes,mean_abs_deviation,final_abs_deviation,mean_regret,collision_rate"
