"""Errors the user can fix. The CLI prints them as one line and exits with status 2."""

from __future__ import annotations


class OmigaInputError(Exception):
    """Bad input from the user: a file, an argument or a dataset that cannot be used.

    The message is a single line that names the offending file or argument and says what is wrong.
    """

    def __init__(self, where: str, problem: str):
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")
