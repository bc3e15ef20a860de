"""The recorder's core: a recording's trigger spec (spec), the recorder fed the live loop's ticks cycle
by cycle (recorder), and a finished take written as an ASAM MDF 4 file (mdf_file). The shell that feeds
it from zenoh and serves it over REST is api.recordings."""
