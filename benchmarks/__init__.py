"""Benchmarks of pbc_formation: one ``bench_<name>.py`` module each.

Run them with ``python -m benchmarks`` (or ``make bench``).

A benchmark module defines ``main()``, which returns its result table: a string, or a list of
rows (mappings sharing their keys, or sequences whose first row is the header). ``main()`` may
print the table itself and return None instead.
"""
