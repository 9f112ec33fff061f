"""A third reader for a deck the cell knows (``detector.deck``: an enrolment's deck folder): each
rack slot's visible upper part matched against the deck's own 52 faces.

The nets read a card from its index and the pips near it; a deck's own faces hold the whole upper
part of each card, so a slot whose index a lamp's highlight washed out is still matched by its pips
and picture, and a card the nets and the detector agree on wrongly (most often in the suit) is
matched against every other. Each face is matched both ways up: a deck printed centred with the same
index in opposite corners gives an enrolment no way to tell up from down on most of its faces
(:func:`.enrol.orient_deck`), and a player may put a card in the box either way up too (a court picture that is not double-headed
then shows its other half). Each crop and face is taken off its smooth shading first (a high pass),
so the light on the rack and the light of the enrolment's photos cancel.

The faces read a slot at two bars (:class:`FaceReads`): sure, to stand against the other readers,
and less sure but still telling their two best cards apart where those cards' faces differ most
(:func:`_contrast`), to second one of them; :func:`.corners.arbitrate` decides with them.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from services.core.cards import DETECTOR_CLASSES, parse_card
from services.core.cell import CARD_H, CARD_W, Geometry
from services.core.config import Intrinsics
from services.core.decks import Deck
from .corners import RackCorners, View, registration

PX_PER_MM = 1.14  # the face view's scale: the pips and the picture, not the glyphs' strokes
# how far each way (crop pixels) a face is looked for about where the slot's own index box puts it,
# and about where the photo's other boxes put it where the detector found none there: a card sits
# up to 4 mm off its slot's place (nicu rack photos: boxes 9 camera pixels off the photo's median)
SEARCH_PX, WIDE_SEARCH_PX = 3, 6
HIGH_PASS_MM = 3.0
# the card's part above any rack's board (mm in the card's frame), less a millimetre at its edges
TOP, BOTTOM, INSET = CARD_H / 2 - 1.0, -5.0, 1.0
# how far the best face's correlation must lead the next card's for the faces to read a slot against
# the other readers (the classifier's card must then be theirs): on 5,850 slots of 450 nicu rack photos
# under random light (150 deals, each from all three photo poses), faces from its enrolment, 80 % of
# the slots led by this much and 1 of them wrongly; by 0.02, 95 % and 22 wrongly (MODEL_CARD.md, session 24)
SURE_LEAD = 0.05
# ... and to second one of them (the detector's card or the classifier's), the lead and the pairwise
# contrast (:func:`_contrast`) the faces need: on 3,120 slots of 240 other nicu photos, 92 % of the slots
# passed both, 1 of them wrongly, where neither other reader read that card; of the 26 slots the
# classifier read wrongly, the faces and the detector read 20 right together (MODEL_CARD.md, session 25)
SECONDING_LEAD, SECONDING_CONTRAST = 0.02, 0.1
# the pairwise contrast looks at this share of the face: where the two cards' faces differ most
CONTRAST_SHARE = 0.1
# a crop's pixels a lamp's highlight washed out: their darkest channel at least WASHED_LEVEL and this
# many times the paper's (:func:`paper_levels`)
WASHED_OVER_PAPER, WASHED_LEVEL = 1.15, 180
# a slot's paper: the 75th percentile of its crop's darkest channel (paper on court cards too), or
# less where a plane fitted across the rack's slots (the lamp's fall-off) puts it lower; a slot whose
# level is off the plane by more than PAPER_FIT is left out of the fit (at most PAPER_OUTLIERS of them):
# on 60 bellot rack photos (seed 5127, a highlight forced over one or two indices), 90 % of the slots
# with no highlight over them lay within 9 % of the plane
PAPER_FIT, PAPER_OUTLIERS = 0.08, 5
# a highlight hides too much of a read where some other card's face differs from the best card's
# mostly (this share of the difference or more) under it: their lead is then no lead
HIDDEN_DIFFERENCE = 0.5
# the faces' best card disputes another reader's card where, over the pixels where the two faces differ
# most (:func:`_contrast`), it matches at least this much better, or leads it by SECONDING_LEAD
DISPUTE_CONTRAST = 0.0


def _high_pass(image: np.ndarray, seen: np.ndarray | None = None) -> np.ndarray:
    """``image`` less its smooth shading; with ``seen`` ([h, w] 0 or 1), the shading of only the
    seen pixels, and 0 at the others."""
    f = image.astype(np.float32)
    sigma = HIGH_PASS_MM * PX_PER_MM
    if seen is None:
        return f - cv2.GaussianBlur(f, (0, 0), sigma)
    weight = np.maximum(cv2.GaussianBlur(seen, (0, 0), sigma), 1e-3)[..., None]
    return (f - cv2.GaussianBlur(f * seen[..., None], (0, 0), sigma) / weight) * seen[..., None]


def paper_level(crop: np.ndarray) -> float:
    return float(np.percentile(_darkest(crop), 75))


def paper_levels(levels: np.ndarray, places: np.ndarray) -> np.ndarray:
    """[13]: each slot's paper level, its own (``levels``, :func:`paper_level`) or the plane's
    fitted to the slots' levels by their ``places`` ([13, 2] pixels) where that is lower: a
    highlight over most of a crop puts its own level at the highlight's."""
    design = np.c_[np.ones(len(levels)), places]
    fitted = np.ones(len(levels), bool)
    for _ in range(PAPER_OUTLIERS + 1):
        plane = design @ np.linalg.lstsq(design[fitted], levels[fitted], rcond=None)[0]
        off = np.where(fitted, np.abs(levels / np.maximum(plane, 1.0) - 1), -1.0)
        if off.max() <= PAPER_FIT or fitted.sum() <= len(levels) - PAPER_OUTLIERS:
            break
        fitted[np.argmax(off)] = False
    return np.minimum(levels, plane)


def washed(crop: np.ndarray, paper: float) -> np.ndarray:
    """[h, w] bool: the pixels of ``crop`` (uint8 BGR) a lamp's highlight washed out, and their
    neighbours: brighter than its ``paper`` level (:func:`paper_levels`) by WASHED_OVER_PAPER."""
    darkest = _darkest(crop)
    bright = (darkest >= WASHED_LEVEL) & (darkest > WASHED_OVER_PAPER * paper)
    if not bright.any():  # the usual crop: nothing to dilate
        return bright
    return cv2.dilate(bright.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0


def _darkest(crop: np.ndarray) -> np.ndarray:
    """[h, w]: each pixel's darkest channel (``min(-1)``, several times faster on a small crop)."""
    return np.minimum(np.minimum(crop[..., 0], crop[..., 1]), crop[..., 2])


def _normalised(images: np.ndarray) -> np.ndarray:
    """[N, D]: each image less its channels' means, over its norm (rows of normalised correlation)."""
    f = images.reshape(len(images), -1, images.shape[-1])
    f = f - f.mean(1, keepdims=True)
    f = f.reshape(len(images), -1)
    return f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-6)


def _window_norms(image: np.ndarray, h: int, w: int) -> np.ndarray:
    """[places]: for each (h, w) window of ``image`` (row-major places), its norm about its channels' means."""
    def sums(a):
        s = cv2.integral(a)  # [H + 1, W + 1, C]
        return s[h:, w:] - s[:-h, w:] - s[h:, :-w] + s[:-h, :-w]
    total, squares = sums(image), sums(image * image)
    return np.sqrt(np.maximum(squares - total * total / (h * w), 0).sum(-1)).ravel() + 1e-6


def _upper_parts(deck: Deck) -> np.ndarray:
    """[52, 2, h, w, 3] per card (DETECTOR_CLASSES order): the upper part of its face and of its
    face turned over, each at PX_PER_MM, high-passed."""
    size = (round((CARD_W - 2 * INSET) * PX_PER_MM), round((TOP - BOTTOM) * PX_PER_MM))
    parts = []
    for name in DETECTOR_CLASSES:
        image = deck.face(parse_card(name)).image
        sx, sy = image.shape[1] / CARD_W, image.shape[0] / CARD_H
        rows = slice(round((CARD_H / 2 - TOP) * sy), round((CARD_H / 2 - BOTTOM) * sy))
        cols = slice(round(INSET * sx), round((CARD_W - INSET) * sx))
        parts.append([_high_pass(cv2.resize(face[rows, cols], size, interpolation=cv2.INTER_AREA))
                      for face in (image, cv2.rotate(image, cv2.ROTATE_180))])
    return np.array(parts)


def _view(search: int) -> View:
    """The crop a face is looked for in: the card's part above the board, ``search`` pixels more each way."""
    margin = search / PX_PER_MM
    width, height = CARD_W - 2 * INSET + 2 * margin, TOP - BOTTOM + 2 * margin
    return View("faces", (0.0, (TOP + BOTTOM) / 2), (width, height), (round(width * PX_PER_MM), round(height * PX_PER_MM)))


def index_centre_mm(deck: Deck) -> tuple[float, float]:
    """The median centre of the deck's top-left index boxes (x, y mm in the card's frame)."""
    x1, y1, x2, y2 = np.median([deck.index_box_fraction(card) for card in deck.faces], 0)
    return ((x1 + x2) / 2 - 0.5) * CARD_W, (0.5 - (y1 + y2) / 2) * CARD_H


class FaceReader:
    """The deck's faces against each slot of a rack photo taken at the photo pose."""

    def __init__(self, deck: Deck, geometry: Geometry, intrinsics: Intrinsics):
        self.deck = deck
        self.views = {search: RackCorners(geometry, intrinsics, _view(search)) for search in (SEARCH_PX, WIDE_SEARCH_PX)}
        parts = _upper_parts(deck)
        self.part_hw = parts.shape[2:4]
        self.parts = _normalised(parts.reshape(-1, *parts.shape[2:]))  # [104, D]: card k both ways up at 2k, 2k + 1
        self.energies = (self.parts.reshape(len(self.parts), -1, 3) ** 2).sum(-1)  # [104, h * w]: per pixel
        self.index_pixels = geometry.slot_index_pixels(intrinsics, index_centre_mm(deck))

    def offsets(self, centres: np.ndarray, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[13, 2] per slot its card's offset from the geometry (camera pixels), by its own index
        box (``centres`` of the detector's boxes, one a slot, at ``slots``) against where this
        deck's index should appear, else the median of the others'; and [13] how far to search there."""
        offsets = np.tile(registration(centres, slots, self.index_pixels), (13, 1))
        search = np.full(13, WIDE_SEARCH_PX)
        offsets[slots] = centres - self.index_pixels[slots]
        search[slots] = SEARCH_PX
        return offsets, search

    def _correlations(self, raw: np.ndarray, hidden: np.ndarray):
        """A slot's crop (``raw``) as [places, D] windows (every place the crop's margin leaves),
        [places, h * w] which of their pixels are seen (None: all, where nothing is ``hidden``, [h, w]
        bool), and [places, 104] their normalised correlations with each face both ways up, over only
        the seen pixels."""
        h, w = self.part_hw
        seen = (~hidden).astype(np.float32) if hidden.any() else None
        crop = _high_pass(raw, seen)
        windows = np.lib.stride_tricks.sliding_window_view(crop, (h, w, 3)).reshape(-1, h * w * 3)
        if seen is None:
            # the faces are zero-mean in each channel, so each window need not be: only its norm about its means
            return windows, None, (windows @ self.parts.T) / _window_norms(crop, h, w)[:, None]
        seen_windows = np.lib.stride_tricks.sliding_window_view(seen, (h, w)).reshape(-1, h * w)
        norms = np.sqrt(np.maximum((seen_windows @ self.energies.T) * (windows * windows).sum(1)[:, None], 1e-12))
        return windows, seen_windows, (windows @ self.parts.T) / norms

    def crop(self, photo: np.ndarray, offset_px, slot: int, search: int = SEARCH_PX) -> np.ndarray:
        """The part of ``slot``'s card above the board, ``search`` pixels more each way, about ``offset_px``."""
        return self.views[search].crop(photo, slot, offset_px)

    def read(self, photo: np.ndarray, offset_px, slot: int, search: int = SEARCH_PX) -> tuple[int, float, float]:
        """The card ``slot`` shows (its crop's own paper level for :func:`washed`): :meth:`read_crop`."""
        crop = self.crop(photo, offset_px, slot, search)
        return self.read_crop(crop, paper_level(crop))

    def read_crop(self, crop: np.ndarray, paper: float) -> tuple[int, float, float]:
        """The card a slot's ``crop`` shows, how far its correlation leads the next card's, and the
        two cards' pairwise contrast (:func:`_contrast`), over the pixels a highlight left (``paper``)."""
        return self._read(crop, washed(crop, paper))[:3]

    def _read(self, crop: np.ndarray, hidden: np.ndarray, against: int = -1) -> tuple[int, float, float, bool]:
        """:meth:`read_crop`, leaving out the ``hidden`` pixels ([h, w] bool), and whether the best
        card disputes card ``against`` (:meth:`_disputes`; False where it is that card, or none is given)."""
        windows, seen, correlation = self._correlations(crop, hidden)
        scores = correlation.max(0).reshape(-1, 2).max(1)  # [52]: each card's best place, either way up
        first, second = np.argsort(scores)[::-1][:2]
        disputes = 0 <= against != first and self._disputes(windows, seen, correlation, scores, int(first), against)
        if seen is not None and self._hidden_rival(correlation, seen, first):
            return int(first), 0.0, 0.0, disputes
        return int(first), float(scores[first] - scores[second]), self._pair_contrast(windows, seen, correlation, first, second), disputes

    def _pair_contrast(self, windows: np.ndarray, seen, correlation: np.ndarray, first: int, second: int) -> float:
        """:func:`_contrast` of the two cards' best matches."""
        (x1, t1, s1), (x2, t2, s2) = (self._best_match(windows, seen, correlation, card) for card in (first, second))
        return _contrast(x1, t1, x2, t2, s1 * s2)

    def _disputes(self, windows: np.ndarray, seen, correlation: np.ndarray, scores: np.ndarray, best: int, card: int) -> bool:
        """Whether the best card's lead over ``card`` means anything: it leads by SECONDING_LEAD, or
        the crop matches it better where the two faces differ most (DISPUTE_CONTRAST). A nicu QC and
        QS differ in their picture's colours and two small suit signs: a plain QC matched QS best by
        0.007, and QC by 0.17 better where the two differ."""
        return bool(scores[best] - scores[card] >= SECONDING_LEAD
                    or self._pair_contrast(windows, seen, correlation, best, card) >= DISPUTE_CONTRAST)

    @staticmethod
    def _best_place(correlation: np.ndarray, card: int) -> tuple[int, int]:
        """The window that matches ``card``'s face best, and whether the face is turned there (0 or 1)."""
        return divmod(int(np.argmax(correlation[:, 2 * card:2 * card + 2])), 2)

    def _hidden_rival(self, correlation: np.ndarray, seen: np.ndarray, card: int) -> bool:
        """Whether some other card's face, the way up ``card``'s matched best, differs from ``card``'s
        mostly (HIDDEN_DIFFERENCE) where the best window's pixels are not ``seen``: a 3 whose middle pip
        a highlight washed out is a 2 there."""
        place, turned = self._best_place(correlation, card)
        faces = self.parts[turned::2]  # [52, D]: every card the same way up
        difference = ((faces - faces[card]) ** 2).reshape(len(faces), -1, 3).sum(-1)  # [52, h * w]
        hidden = difference @ (1 - seen[place]) / np.maximum(difference.sum(1), 1e-12)
        hidden[card] = 0.0
        return bool(hidden.max() >= HIDDEN_DIFFERENCE)

    def _best_match(self, windows: np.ndarray, seen, correlation: np.ndarray, card: int):
        """The window that matches ``card``'s face best, that face the right way up ([h, w, 3] each),
        and [h, w, 1] which of the window's pixels are seen."""
        place, turned = self._best_place(correlation, card)
        shape = (*self.part_hw, 3)
        seen_there = np.ones((*self.part_hw, 1), np.float32) if seen is None else seen[place].reshape(*self.part_hw, 1)
        return windows[place].reshape(shape), self.parts[2 * card + turned].reshape(shape), seen_there

    def reads(self, photo: np.ndarray, centres: np.ndarray, slots: np.ndarray, against: np.ndarray | None = None) -> FaceReads:
        """Per slot the card the faces read, at each bar, and whether their best disputes the card
        ``against`` it ([13], the classifier's; :meth:`_disputes`); each face looked for about where the
        detector's index boxes (``centres``, one a slot, at ``slots``) put its card (:meth:`offsets`)."""
        best, sure, seconding = (np.full(13, -1, np.int64) for _ in range(3))
        disputed = np.zeros(13, bool)
        against = np.full(13, -1) if against is None else against
        offsets, search = self.offsets(centres, slots)
        crops = [self.crop(photo, offsets[slot], slot, search[slot]) for slot in range(13)]
        papers = paper_levels(np.array([paper_level(crop) for crop in crops]), self.index_pixels)
        objecting = np.full(13, -1, np.int64)
        for slot, (crop, paper) in enumerate(zip(crops, papers)):
            hidden = washed(crop, paper)
            card, lead, contrast, disputed[slot] = self._read(crop, hidden, int(against[slot]))
            best[slot] = card
            if lead >= SURE_LEAD:
                sure[slot] = card
            if lead >= SURE_LEAD or (lead >= SECONDING_LEAD and contrast >= SECONDING_CONTRAST):
                seconding[slot] = card
            if hidden.any():  # the whole crop matched, highlight and all
                card, lead, _, _ = self._read(crop, np.zeros_like(hidden))
            objecting[slot] = card if lead >= SURE_LEAD else -1
        return FaceReads(best, sure, seconding, objecting, disputed)


@dataclass(frozen=True)
class FaceReads:
    """Per slot (13) the card the deck's faces match best (``best``), and that card where they are
    sure enough, else -1: ``sure``, at the bar to stand against the other readers (SURE_LEAD), and
    ``seconding``, at the bar to agree with one of them (SECONDING_LEAD and SECONDING_CONTRAST, or
    SURE_LEAD); ``objecting``, the card they are sure of matched over the whole crop, highlight and
    all (-1 where not sure; None: ``sure``): no read, but a read against it is refused; ``disputed``,
    [13] bool, where ``best`` disputes the card the faces were asked about (None: wherever it is another)."""
    best: np.ndarray
    sure: np.ndarray
    seconding: np.ndarray
    objecting: np.ndarray | None = None
    disputed: np.ndarray | None = None


def _masked_correlation(x: np.ndarray, t: np.ndarray, mask: np.ndarray) -> float:
    x = x - (mask * x).sum((0, 1)) / mask.sum()
    t = t - (mask * t).sum((0, 1)) / mask.sum()
    return float((mask * x * t).sum() / np.sqrt((mask * x * x).sum() * (mask * t * t).sum() + 1e-12))


def _contrast(x1: np.ndarray, t1: np.ndarray, x2: np.ndarray, t2: np.ndarray, seen: np.ndarray | float = 1.0) -> float:
    """How much better window ``x1`` matches face ``t1`` than ``x2`` matches ``t2``, over only the
    pixels where the two faces differ most (CONTRAST_SHARE) and both windows are ``seen`` ([h, w, 1]):
    a club and a spade of one rank differ in a few small pips, which the whole faces' correlations
    barely tell apart, and a lead that the difference itself contradicts (below 0) is noise."""
    difference = cv2.GaussianBlur(np.abs(t1 - t2).sum(-1), (0, 0), 1.0)
    mask = (difference >= np.quantile(difference, 1 - CONTRAST_SHARE)).astype(np.float32)[..., None] * seen
    if not mask.any():
        return 0.0
    return _masked_correlation(x1, t1, mask) - _masked_correlation(x2, t2, mask)
