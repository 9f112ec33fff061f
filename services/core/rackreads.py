"""The 13 cards of one rack from its photos. The cards do not move between the photos of one look
(only the camera does), so a slot one photo reads surely counts for the others: a glare that hides
one index in the first photo and another in the second no longer costs the read. A slot two photos
read as different cards is never taken from these photos (one of them is wrong)."""
from __future__ import annotations

RACK_SLOTS = 13


class RackReads:
    def __init__(self) -> None:
        self.seen: dict[int, set[str]] = {}  # slot -> every card a photo read there surely

    def add(self, reply: dict) -> dict[int, str] | None:
        """Take a detect reply's surely read slots (``settled``: slot -> card; every slot of a read
        accepted whole); the rack's 13 cards by slot once every slot has one card and no card is
        in two slots, else None."""
        for slot, card in reply.get("settled", {}).items():
            if str(slot).isdigit() and int(slot) < RACK_SLOTS:
                self.seen.setdefault(int(slot), set()).add(str(card))
        if len(self.seen) < RACK_SLOTS or any(len(cards) > 1 for cards in self.seen.values()):
            return None
        read = {slot: next(iter(cards)) for slot, cards in sorted(self.seen.items())}
        return read if len(set(read.values())) == RACK_SLOTS else None

    def summary(self) -> str:
        """How far the photos so far got, for a person."""
        torn = sorted(slot for slot, cards in self.seen.items() if len(cards) > 1)
        text = f"{len(self.seen) - len(torn)} of {RACK_SLOTS} slots read in the photos so far"
        return text + (f"; read differently by two photos: slot {', '.join(map(str, torn))}" if torn else "")
