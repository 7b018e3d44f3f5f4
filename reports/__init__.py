"""Reports: read evaluate and sweep outputs (files only), render HTML, record, and gate regressions."""
