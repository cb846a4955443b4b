"""The table every benchmark prints: figure, value, unit and ratio against the same-run baseline."""

HEADER = ("figure", "value", "unit", "ratio")


def format_table(rows: list[tuple[str, str, str, str]], header: tuple[str, ...] = HEADER) -> list[str]:
    widths = [max(len(r[i]) for r in [*rows, header]) for i in range(4)]

    def line(a: str, b: str, c: str, d: str) -> str:
        return f"{a:<{widths[0]}}  {b:>{widths[1]}}  {c:<{widths[2]}}  {d:>{widths[3]}}"

    lines = [line(*header)]
    lines.append("-" * len(lines[0]))
    lines += [line(*r) for r in rows]
    return lines
