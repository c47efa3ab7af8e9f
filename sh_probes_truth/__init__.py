"""Independent references for the tests and benchmarks, kept out of the shipped add-on (scripts/package.py
zips ``sh_probes_addon/`` only). ``plane``: irradiance from one Cycles render of tiny white planes."""
