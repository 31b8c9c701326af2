"""Performance suites of `cuas bench` (the suite table is cuas.bench.SUITES), the row type
(cuas.bench.rows.BenchRow) and the long fuzz run (`make fuzz`)."""
