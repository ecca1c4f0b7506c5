"""Who holds the operator role: the first browser client to connect; the others watch. When the holder
leaves, the longest-connected watcher takes the role over."""

from __future__ import annotations


class OperatorRole:
    def __init__(self) -> None:
        self.clients: list[int] = []  # in order of connection

    @property
    def holder(self) -> int | None:
        return self.clients[0] if self.clients else None

    def connect(self, client_id: int) -> bool:
        """Register a client; True if it holds the role."""
        if client_id not in self.clients:
            self.clients.append(client_id)
        return self.holder == client_id

    def disconnect(self, client_id: int) -> int | None:
        """Forget a client; returns the client that newly holds the role, if the holder changed."""
        was = self.holder
        if client_id in self.clients:
            self.clients.remove(client_id)
        return self.holder if self.holder != was else None
