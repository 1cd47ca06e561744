"""The one exception type users see: it names the file, the key and the line."""
from __future__ import annotations


class PlantError(Exception):
    """A problem with what the user wrote (or asked for), located in the plant file."""

    def __init__(self, message: str, file: str = "", key: str = "", line: int | None = None):
        super().__init__(message)
        self.message = message
        self.file = file
        self.key = key
        self.line = line

    def located(self, file: str, key: str = "", line: int | None = None) -> "PlantError":
        """A copy with the file (and, where missing, the key and line) filled in."""
        return PlantError(self.message, self.file or file, self.key or key,
                          self.line if self.line is not None else line)

    def __str__(self) -> str:
        where = self.file or "<plant>"
        if self.line is not None:
            where += f":{self.line}"
        if self.key:
            where += f": {self.key}"
        return f"{where}: {self.message}"
