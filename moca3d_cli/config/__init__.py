"""The recipe's sections as dataclasses, one module per concern, below every stage.

They import no stage and no torch: the command table (commands.py) imports them all for every command,
and each stage imports its own from here.
"""
