"""`companion replay`: read, summarise, plot, re-stream and re-check recorded flights.

    LOG.tlog + LOG.json --load.py-->   records, damage, the flight's setup and report
                        --rerun.py-->  the flight machine re-run on the logged inputs; the check
                        --summary.py--> vehicle, phases, modes and who set them, path, rates, report
                        --stream.py-->  the vehicle's frames to a ground station (--out)

The command line (its flags, exit codes and printing) is companion/commands/replay.py's; this package
holds what it does.
"""
