"""The command line: one thin module per command. The only place that prints or exits."""
