"""The set-up of a process: its parameters (checked against what the wire carries) and
its command line (argument types, logging, exit codes)."""
