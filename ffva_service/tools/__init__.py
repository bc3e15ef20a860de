"""The tools around the controller: the `ffva` command line and what only it runs (the stack launcher,
offline simulation and its fast path, benchmarks, the soak, reports, live identification). They wire
the core, the shells, the emulator and the API together; nothing in the core or the shells imports
them.
"""
