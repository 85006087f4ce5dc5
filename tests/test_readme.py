"""README.md is a short entry page (what it is, a figure, set-up, install, usage, features, citing, development);
every table it carried before it became one lives on in a docs page, and its links resolve."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"

#: The tables that the README carried when it was the manual, each as (the docs page that holds it now, its header
#: row there, the first cells of the README's rows, by the name each row starts with). A row of grouped keywords
#: (``learning_rate``, ``learning_starts``, ...) is found when each keyword starts a row of one of the page's tables.
MOVED_TABLES: list[tuple[str, str, list[str]]] = [
    (
        "docs/installation.md",
        "| command | total | of which install | of which the work |",
        ["`make demo`", "`make test`"],
    ),
    (
        "docs/guide/sac_compat.md",
        "| | default (paper, Table 2) |",
        ["optimiser", "batch, buffer, UTD", "returns", "critic", "temperature", "augmentation"],
    ),
    (
        "docs/guide/diagnostics.md",
        "| Table 1 row | switch |",
        [
            "(a) no normalization layers",
            "(b) no input normalization (image and action input normalisations)",
            "(c) LayerNorm without \N{GREEK SMALL LETTER GAMMA}, \N{GREEK SMALL LETTER BETA}",
            "(d) no residual connections",
            "(e) no weight decay",
            "(f) scalar MSE critic",
            "(g) no reward scaling",
        ],
    ),
    (
        "docs/guide/sac_compat.md",
        "| keyword | SB3's default | VSimbaSAC's default and meaning |",
        [
            *("learning_rate", "learning_starts", "gradient_steps", "n_steps", "ent_coef", "buffer_size"),
            *("batch_size", "tau", "gamma", "train_freq", "action_noise", "target_update_interval", "target_entropy"),
            *("replay_buffer_class", "replay_buffer_kwargs", "optimize_memory_usage", "use_sde", "sde_sample_freq"),
            *("use_sde_at_warmup", "stats_window_size", "tensorboard_log", "verbose", "seed", "device"),
            *("policy_kwargs", "net_arch", "activation_fn", "log_std_init", "use_expln", "clip_mean"),
            *("features_extractor_class", "features_extractor_kwargs", "normalize_images", "optimizer_class"),
            *("optimizer_kwargs", "n_critics", "share_features_extractor"),
        ],
    ),
]


def tables(text: str) -> dict[str, list[str]]:
    """Each markdown table of ``text`` by its header row: the first cells of its rows."""
    found: dict[str, list[str]] = {}
    lines = text.splitlines()
    for i, line in enumerate(lines[:-1]):
        if line.startswith("|") and re.match(r"^\|(\s*:?-+:?\s*\|)+$", lines[i + 1]):
            rows = []
            for row in lines[i + 2 :]:
                if not row.startswith("|"):
                    break
                rows.append(row.split("|")[1].strip())
            found[line.strip()] = rows
    return found


def test_readme_is_short_and_in_order() -> None:
    text = README.read_text()
    assert len(text.splitlines()) <= 150
    headings = re.findall(r"^## (.+)$", text, flags=re.MULTILINE)
    assert headings == [
        "Set-up: two commands on a fresh machine",
        *("Install", "Usage", "Features", "Citing", "Development"),
    ]
    assert text.index("![") < text.index("## Set-up"), "the figure comes before the set-up"
    # The two set-up commands with measured times, the same rows as the installation page's measurements.
    rows = re.findall(r"^\| `make (?:demo|test)` \| \d+ min \d+ s \|.*$", text, flags=re.MULTILINE)
    assert len(rows) == 2 and all(row in (REPO / "docs" / "installation.md").read_text() for row in rows)


def test_readme_links_resolve() -> None:
    text = README.read_text()
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    local = [link for link in links if not re.match(r"^[a-z]+://", link)]
    assert local, "the README links its docs pages"
    for link in local:
        path, _, anchor = link.partition("#")
        target = REPO / path
        assert target.exists(), f"README links {link}, which does not exist"
        if anchor:
            slugs = {
                re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")
                for heading in re.findall(r"^#+ (.+)$", target.read_text(), flags=re.MULTILINE)
            }
            assert anchor in slugs, f"README links {link}: no such heading in {path}"


def test_every_table_the_readme_carried_is_in_the_docs() -> None:
    for page, header, first_cells in MOVED_TABLES:
        page_tables = tables((REPO / page).read_text())
        assert header in page_tables, f"{page} has no table {header!r}"
        names = set(page_tables[header])
        # a keyword may also start a row of the page's other tables (policy keywords), or share a row with others
        keywords = {name for rows in page_tables.values() for cell in rows for name in re.findall(r"`(\w+)`", cell)}
        missing = [cell for cell in first_cells if cell not in names and cell not in keywords]
        assert not missing, f"{page}, table {header!r}: no rows for {missing}"


def test_table_reader_on_a_made_up_page() -> None:
    page = "text\n\n| a | b |\n|---|---|\n| `x`, `y` | 1 |\n| z | 2 |\n\nmore\n| c |\n|:-:|\n| w |\n"
    assert tables(page) == {"| a | b |": ["`x`, `y`", "z"], "| c |": ["w"]}
