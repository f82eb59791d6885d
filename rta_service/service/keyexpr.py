"""Every Zenoh key expression of the RTA service, built and parsed in this one module.

The service and the client both take their keys from :class:`ServiceKeys`, so
the two sides name the same keys by construction (the table in
``docs/protocol.md``, "Keys")::

    rta/<svc>/<agent>/filter    queryable       one decision (request/reply)
    rta/<svc>/team/filter       queryable       several agents' decisions in one query (team request)
    rta/<svc>/<agent>/state     subscribed      streaming: the agent's part of the state
    rta/<svc>/<agent>/desired   subscribed      streaming: a desired command
    rta/<svc>/<agent>/safe      published       streaming: the filtered (or fail-safe) command
    rta/<svc>/<agent>/error     published       streaming: a rejected stream message
    rta/<svc>/<agent>/reset     queryable       reset one agent
    rta/<svc>/reset             queryable       reset every agent
    rta/<svc>/status            queryable       status and counters
    rta/<svc>/alive             liveliness      present while a replica leads (decides)
    rta/<svc>/replica/<rank>/<zid>          liveliness  one per running replica (the election's members)
    rta/<svc>/leader/<term>/<rank>/<zid>    liveliness  the leading replica's claim (the election's leader)

``<svc>`` is one key chunk (``config.check_service_name`` refuses ``/`` and
wildcards), so the agent is always the third chunk of a per-agent key. The
service declares its per-agent keys once, with :data:`ANY_AGENT` in the agent
chunk, and reads the agent back from the key each message arrives on
(:func:`agent_of`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

ROOT = "rta"  # the first chunk of every key
ANY_AGENT = "*"  # the agent chunk of the service's declarations: one per key kind, not per agent

_AGENT_CHUNK = 2  # rta / <svc> / <agent> / ...
TEAM = "team"  # rta / <svc> / team / filter: the team request's key (so no agent may be named "team")
_MEMBER = "replica"  # rta / <svc> / replica / <rank> / <zid>: five chunks, never a per-agent key (four)
_LEADER = "leader"  # rta / <svc> / leader / <term> / <rank> / <zid>


@dataclass(frozen=True)
class ServiceKeys:
    """The keys of one service (``rta/<service>/...``)."""

    service: str

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.service}"

    # ---------------------------------------------------------------- per agent
    def filter(self, agent: str) -> str:
        return f"{self.prefix}/{agent}/filter"

    def state(self, agent: str) -> str:
        return f"{self.prefix}/{agent}/state"

    def desired(self, agent: str) -> str:
        return f"{self.prefix}/{agent}/desired"

    def safe(self, agent: str) -> str:
        return f"{self.prefix}/{agent}/safe"

    def error(self, agent: str) -> str:
        return f"{self.prefix}/{agent}/error"

    def agent_reset(self, agent: str) -> str:
        return f"{self.prefix}/{agent}/reset"

    # ---------------------------------------------------------------- whole service
    @property
    def team_filter(self) -> str:
        """The team request's key: it matches the per-agent ``*/filter`` declaration too (see :func:`is_team`)."""
        return f"{self.prefix}/{TEAM}/filter"

    @property
    def reset(self) -> str:
        return f"{self.prefix}/reset"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def alive(self) -> str:
        return f"{self.prefix}/alive"

    # ---------------------------------------------------------------- replica election (liveliness)
    def member(self, rank: int, zid: str) -> str:
        """A running replica's token: ``rank`` orders the replicas (the lowest standby is next to lead)."""
        return f"{self.prefix}/{_MEMBER}/{int(rank)}/{zid}"

    @property
    def members(self) -> str:
        return f"{self.prefix}/{_MEMBER}/*/*"

    def claim(self, term: int, rank: int, zid: str) -> str:
        """The leading replica's token: ``term`` counts the elections (a higher term wins a split brain)."""
        return f"{self.prefix}/{_LEADER}/{int(term)}/{int(rank)}/{zid}"

    @property
    def claims(self) -> str:
        return f"{self.prefix}/{_LEADER}/*/*/*"

    def parse_member(self, key: Any) -> tuple[int, str]:
        """``(rank, zid)`` of a member token's key; ValueError for any other key."""
        rank, zid = _tail(key, f"{self.prefix}/{_MEMBER}/", 2)
        return _nonneg_int(rank, key), zid

    def parse_claim(self, key: Any) -> tuple[int, int, str]:
        """``(term, rank, zid)`` of a leader claim's key; ValueError for any other key."""
        term, rank, zid = _tail(key, f"{self.prefix}/{_LEADER}/", 3)
        return _nonneg_int(term, key), _nonneg_int(rank, key), zid


def is_wildcard(key: Any) -> bool:
    """Whether a key expression has a wildcard chunk (``*``, ``**`` or ``$*``, all spelled with ``*``).

    A query on such a key (``get("rta/**")``, what a discovery tool sends) reaches the service's
    queryables too: the service answers it only with its status and never lets it change state
    (no filter step, no reset) nor reach a per-agent handler (docs/protocol.md, "Keys")."""
    return "*" in str(key)


def is_team(key: Any) -> bool:
    """Whether a concrete key is the team request's (``rta/<svc>/team/filter``): the per-agent filter
    queryable, declared on ``rta/<svc>/*/filter``, receives it too and leaves it to the team one."""
    chunks = str(key).split("/")
    return len(chunks) == 4 and chunks[_AGENT_CHUNK] == TEAM and chunks[3] == "filter"


def agent_of(key: Any) -> str:
    """The agent chunk of a concrete per-agent key (a ``str`` or a ``zenoh.KeyExpr``).

    The transport calls it only for keys without wildcards (:func:`is_wildcard`). A key with
    fewer chunks raises IndexError (it cannot match a per-agent declaration).
    """
    return str(key).split("/")[_AGENT_CHUNK]


def reset_agents(key: Any) -> list[str] | None:
    """The agents a reset query on a concrete ``key`` names: ``[agent]`` for
    ``rta/<svc>/<agent>/reset``, None (every agent) for ``rta/<svc>/reset``."""
    chunks = str(key).split("/")
    return [chunks[_AGENT_CHUNK]] if len(chunks) == 4 else None


def _tail(key: Any, head: str, n: int) -> list[str]:
    key = str(key)
    chunks = key[len(head):].split("/") if key.startswith(head) else []
    if len(chunks) != n or not all(chunks) or "*" in key:
        raise ValueError(f"not a {head}{'/'.join(['...'] * n)} token key: {key!r}")
    return chunks


def _nonneg_int(chunk: str, key: Any) -> int:
    if not (chunk.isascii() and chunk.isdigit()):  # ASCII digits only: no sign, no spaces, no "1e3"
        raise ValueError(f"not a non-negative integer chunk {chunk!r} in token key {str(key)!r}")
    return int(chunk)
