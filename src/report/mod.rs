//! Reports: report.json, nodes.csv and figures of a finished run.
