"""The EF-vs-surrogate study: one command, report and figures."""
