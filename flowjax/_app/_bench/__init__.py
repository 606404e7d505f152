from ._runner import (
    SUITES as SUITES,
    format_markdown as format_markdown,
    format_table as format_table,
    run_suites as run_suites,
    write_json as write_json,
)
