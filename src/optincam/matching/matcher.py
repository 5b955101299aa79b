"""Who is shown: tag-tracklet matching with privacy rules that fail closed.

:func:`match` works on a whole recording; :class:`OnlineMatcher` (and its driver
:func:`match_online`) decides frame by frame, causally, as a live system would.

Both compute the costs of :mod:`optincam.matching.costs` (by default on the tags'
smoothed states where the tag tracks carry them: Rauch-Tung-Striebel offline, fixed-lag
over the output delay online; ``smoothed_tags``), solve the program of
:mod:`optincam.matching.assignment`, and then reveal a tracklet row (``tag_id`` set) only if
all of the following hold; otherwise the row is masked (``tag_id == ""``) and the
``mask_reason`` column says why (the first rule that failed).

Moments (``moment_period_s``, default 0.1 s): only the frames of a 0.1 s grid are moments
(:func:`~optincam.matching.costs.moment_frames`), so every count of moments below (the
minimum of valid moments, evidence, leads, the rivals' common moments) means the same
time at any camera frame rate (about; see :mod:`optincam.matching.costs`); at 10 fps or
less every frame is a moment.

Evidence (beyond the paper, ``objective="evidence"``, ``min_evidence``). A pair's
*evidence* is ``n (c_th - c)``: the summed margin of its ``n`` valid moments below
``c_th`` (``c`` their mean distance). The program maximises the total evidence of the
assignment instead of the paper's ``sum 1 / c``: ``1 / c`` does not grow with the moments,
so it prefers many short fragments (each a chance fit) over the one long tracklet of the
carrier. A pair is a variable only if its evidence is at least ``min_evidence``: a short
tracklet that happens to stay near a tag for two seconds is not enough to reveal anyone
(on the simulator, wrong pairs with 20-50 moments reach ``c <= c_th`` about as often as
true ones). One person's track is often cut into fragments (the tracker ends a track where
its association is contested); a fragment may then count the evidence of its best *chain*
for that minimum: fragments of the same tag, each with ``c <= c_th`` and at least
``chain_min_moments`` moments, each starting at most ``chain_gap_s`` after the previous one
ended, near where it stopped (:func:`chain_evidence`). Only unambiguous links count
(``chain_unique``): where two plausible fragments could continue one, or one could
continue two, neither link does. Offline the chain runs through the fragment both ways
(what came before it, and what follows where that holds a fragment with ``min_evidence``
of its own); online it ends in it (nothing later is known), and a fragment that reaches
``min_evidence`` only through its chain must not have fallen behind anyone present
(``chain_min_lead``: its :func:`alternative_lead` at least 0; the carrier untracked for a
moment after a cut, a bystander's new track starting where the carrier's ended, would
otherwise take the carrier's evidence). Its own cost still has to pass ``c_th`` and the
rival rules below still compare it with every other tracklet present.

The rules:

``no_calibration``
    The matching thresholds (``params``) are missing.
``unassigned``
    The tracklet is not assigned to any tag. This includes pairs with fewer than
    ``min_common_moments`` valid moments (too young to judge) and costs above ``c_th``.
``tag_stale``
    The assigned tag has no *valid reading* within ``max_tag_gap_s`` of the frame time
    (its readings stopped, or its states became too uncertain to check the carrier). A
    valid reading is a tag-track row that came from a measurement (``extra['used']`` when
    present), with a finite state and a covariance whose largest eigenvalue is <=
    ``stale_u_factor * u_th`` (default: ``u_th``). Online, a row whose tag is still read
    but too uncertain stays revealed for up to ``isolated_unverified_s`` after its last
    valid moment while no other person's head came near its own (``contact_head_sizes``)
    and its track missed no frame.
``tag_rival``
    Another tag competes for the tracklet: it has enough common moments and a cost below
    ``ambiguity_ratio * max(c, ambiguity_floor)``, ``c`` the assigned tag's cost (the
    floor: two costs that are both small are both plausible, whatever their ratio).
``tracklet_rival``
    Another tracklet in the same frame is about as close to the assigned tag: over the
    moments when both have a valid distance to that tag (at least ``rival_min_common``),
    its mean distance is below ``ambiguity_ratio * max(m, ambiguity_floor)``, ``m`` this
    tracklet's mean (or, with ``rival_margin`` set, its summed distance exceeds this
    tracklet's by less than that margin). (Someone walking right beside the carrier: we
    cannot tell who carries the tag.) Offline (``rival_span_s``) a rival counts over its
    track's whole span and half a second around it, frames it missed included. Online a
    tracklet masked as a rival stays masked until no rival has counted for a second
    (``rival_hold_s``); with ``rival_persists`` a rival also counts for
    ``chain_gap_s`` after its track ended, and a tracklet too young for the comparison
    (fewer than ``rival_min_common`` moments) counts as a rival while its mean distance so
    far passes the same test: the person beside the carrier may be back under a new
    track id. A tracklet whose lead over every alternative reaches ``alternative_margin``
    (:func:`alternative_lead`: it stayed distinguishably closer to the tag than anyone
    else present, summed over its moments) has no rival: someone beside the carrier for
    a while cannot explain the tag over the carrier's whole track. Offline
    (``chain_lead``) the lead is that of the tracklet's chain of fragments.
``tag_away`` (``away_window_s``)
    Online: the tracklet's recent moments with its tag are far from it on average (the
    track may have switched people), or the track reappeared less than ``away_window_s``
    ago after going unseen for more than ``reacquire_gap_s`` (it may have been picked up
    on someone else). Offline (``away_factor_offline``): its moments around the row are
    far from the tag on average.
``tag_shared`` (``overlap_tolerance_s``)
    Another tracklet assigned to the same tag spans this row's time too, within
    ``rival_span_s`` (online: its rows so far): tracklets of one tag may overlap by up
    to ``overlap_tolerance_s`` (beyond the paper's Eq. 4), and in the overlap one of the
    two boxes may be on someone else.
``moment_ambiguous`` (off by default: ``check_moment_ambiguity``)
    At this frame the tracklet's ground position is near-equally close to another tag:
    that tag's Mahalanobis distance is below ``ambiguity_ratio * max(d, ambiguity_floor)``,
    ``d`` the assigned tag's (tag states at the frame time interpolated, or held from the
    nearest reading within ``max_tag_gap_s``; tags that are uncertain there, eigenvalue
    > ``u_th``, are ignored; rows without a ground position skip this rule).

Offline the carrier model (``MatchingConfig.carrier_hmm``, :mod:`~optincam.matching.
carrier_hmm`) then overrides two of these: a row masked as ``unassigned`` or
``tracklet_rival`` is revealed where the model is sure of exactly one tag for it (its
posterior at least ``reveal_posterior`` under the model and its two doubt variants), the
pair has ``min_common_moments`` valid moments, the tag's readings are fresh (as for
``tag_stale``), the tracklet is not away from the tag around the row (as for ``tag_away``,
over all its moments with that tag), it overlaps no tracklet the assignment gave that tag
(Eq. 4 with ``overlap_tolerance_s``) and the frame shows no other box of that tag (beside
one of the rules' own, the row keeps its reason; two of the model's: both ``tag_shared``);
``moment_ambiguous`` then applies to it as to any shown row. A row shown by the rules for
one tag is masked as ``tag_rival`` where the model is sure of another tag for it. A row
the model reveals has its posterior as confidence. The model follows the carrier across
the person tracker's cuts by links from each tracklet's end to those beginning within
``carrier_hmm.link_window_s`` after it (:func:`tracklet_links`); with
``chain_min_lead_offline`` set, a row sure only through a link needs that lead.

Confidence (tracklet level, [0, 1], 0 when masked): with ``c`` the assigned cost, ``n`` its
valid moments and ``c_alt`` the lowest cost of another tag with enough moments for the
same tracklet, capped at ``confidence_ref_factor * c_th``::

    confidence = (1 - c / c_alt) * n / (n + confidence_half_moments)

(the relative margin to the best alternative, shrunk while there is little evidence).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from functools import partial

import numpy as np
import scipy.sparse as sp

from optincam.io.calibration import MatchingParams
from optincam.io.tables import Identities, TagTracks, Tracklets
from optincam.matching.assignment import solve_assignment
from optincam.matching.carrier_hmm import (
    CarrierHmmConfig,
    carrier_posteriors,
    fill_off_moments,
    link_weights,
    log_ratios,
)
from optincam.matching.costs import (
    PairCosts,
    compute_costs,
    distances_packed,
    finite_difference_velocity,
    ground_covariances,
    has_smoothed,
    max_eig_2x2,
    moment_frames,
    pack_states,
    refined_states,
    spans_gap,
    tag_arrays,
    tag_states,
    used_mask,
    with_velocity,
)

REASONS = ("", "no_calibration", "unassigned", "tag_stale", "tag_rival", "tracklet_rival",
           "moment_ambiguous", "tag_away", "tag_shared")
(_R_OK, _R_NOCAL, _R_UNASSIGNED, _R_STALE, _R_TAGRIVAL, _R_TRACKRIVAL, _R_MOMENT,
 _R_AWAY, _R_SHARED) = range(9)


@dataclass(frozen=True)
class MatchingConfig:
    """Matching settings beyond the calibrated thresholds ``c_th`` and ``u_th``.

    Attributes:
        min_common_moments: Fewest valid common moments (tracklet frames with a tag state
            and a ground position) for a pair to be admissible. Default 20 (2 s at 10
            fps). With 10, online recall rose a little on the simulator but one held-out
            23-person scene revealed the wrong person offline
            (``benchmarks/configs/min_common_10.json``; docs/RESULTS.md at 39cc3c2).
        default_ground_var_m2: Per-axis variance (m^2) of a tracklet ground position that
            comes without a covariance. Default 0.1 (0.32 m standard deviation).
        max_interp_gap_s: Longest interval between two tag outputs across which the tag
            state is interpolated to a frame time; there is no extrapolation. Default 1.0.
        max_tag_gap_s: A row is masked unless its tag has a valid reading within this of
            the frame time. Default 1.0.
        objective_eps: Costs below this count as this in the objective ``1 / c``.
            Default 1e-3.
        ambiguity_ratio: Ratio margin of the ambiguity rules (tag rival, tracklet rival,
            moment). Default 1.25.
        ambiguity_floor: Costs and distances below this count as this in the ambiguity
            rules. Default 1.0 (the paper's d_th: a correct pair's distances are of
            order 1).
        check_tracklet_rivals: Apply the ``tracklet_rival`` rule. Default True.
        check_moment_ambiguity: Apply the ``moment_ambiguous`` rule. Default False (on the
            simulator it masked a tenth of the carriers' frames without preventing any
            misidentification: the tracklet-level rules already decide).
        confidence_half_moments: Moments at which the evidence factor of the confidence
            is 1/2. Default 20.
        confidence_ref_factor: The alternative cost in the confidence is capped at this
            times ``c_th``. Default 3.0.
        formulation: ``"clique"`` or ``"pairwise"`` rows for the overlap constraint.
        solver: ``"auto"``, ``"lp_first"`` or ``"milp"`` (see ``solve_assignment``).
        online_window_s: Length of the online sliding window, seconds. Default 15.
        smoothed_tags: Use the tags' smoothed states where the tag tracks carry them
            (extra columns ``x_smooth_m`` ...; online only fixed-lag ones, fed when
            known). ``"filtered_cov"`` / ``"mean_cov"``: smoothed means with the filtered
            / the averaged covariance. Default True.
        max_moment_distance: Each moment's distance counts at most this much in the
            costs (robust mean). Default inf (the paper's plain mean).
        objective: ``"evidence"`` (default; see the module docstring) or
            ``"inverse_cost"`` (the paper's ``sum 1 / c``).
        min_evidence: Least evidence ``n (c_th - c)`` of a pair (chain) to be a variable.
            Default 30 (e.g. 60 moments at cost 1.0, 150 at 1.3). 0: the paper's rule.
        rival_margin: None (default): the ratio form of ``tracklet_rival``; a number: the
            evidence form (see the module docstring).
        rival_min_common: Fewest common moments for a ``tracklet_rival`` comparison.
            Default 10.
        chain_gap_s: Longest gap between two fragments of a chain. Default 1.0 s; 0: no
            chains.
        chain_min_moments: Fewest moments of a fragment in a chain. Default 10.
        chain_unique: A link counts in a chain only where it is unambiguous for the tag:
            the fragment has no other plausible predecessor (cost <= ``c_th``, at least
            ``chain_min_moments`` moments, within the gate) and its predecessor no other
            plausible successor. Where two people's fragments could both continue the
            carrier's (a contested cut: the tracker could not tell them apart either),
            the tag cannot say which one is the carrier's from the link: each must then
            reach ``min_evidence`` on its own. Default True (on the development scenes it
            raised offline recall and lowered misidentification, see docs/RESULTS.md at 39cc3c2);
            False: every link in the gate counts (before session 5).
        chain_both_ways: Offline, the chain evidence of a fragment is that of the best
            chain through it (the fragments before and after it), so the short first
            fragment of a long track counts the rest too, where what follows it holds a
            fragment with ``min_evidence`` of its own (a weak fragment leans on a strong
            one after it, never on another weak one). Default True; False: only the
            chain ending in it, as online (where nothing later is known).
        scale_sd: Offline: prior standard deviation of a per-pair depth scale of the
            head-width ground positions fitted in the costs (``costs.fit_scales``).
            Default 0: no fit (measured: it lets wrong pairs fit as well as true ones,
            see docs/RESULTS.md at 39cc3c2).
        velocity_sd_mps: Beyond the paper: each moment also compares velocities. The
            tag's and the tracklet's ground velocities are finite differences of their
            positions over ``+-velocity_half_s`` (offline; online the ``2
            velocity_half_s`` before the moment, causal), and the moment's distance
            becomes ``sqrt((D_pos^2 + D_vel^2) / 2)``, ``D_vel`` the velocity difference
            over this per-axis standard deviation (the root mean over the four
            dimensions keeps costs on the paper's scale, so ``c_th`` keeps its
            meaning). A moment without both velocities keeps ``D_pos``. Two people
            side by side are told apart by where they go, and a biased UWB position
            (NLoS) biases its velocity much less. Default 0.4 m/s; None: positions
            only (see docs/RESULTS.md at 39cc3c2 for both).
        velocity_half_s: Half-width of the velocity difference. Default 1.0 s.
        online_velocity: Use the velocity term online too: True, False, or ``"auto"``
            (default): only when the tag states are fixed-lag smoothed over at least
            ``velocity_half_s`` (an output delay of that much or more), where it
            raised online recall on the simulator; at shorter delays it cost recall
            but lowered misidentification (``benchmarks/identification.py`` with
            ``benchmarks/configs/online_velocity_always.json``; docs/RESULTS.md at 39cc3c2).
        chain_jump_m, chain_speed_mps: A fragment continues another in a chain only if
            it starts within ``chain_jump_m + chain_speed_mps * gap`` of where the other
            ended (ground positions). Defaults 1.0 m and 1.5 m/s; inf: no gate.
        rival_persists: Online: a ``tracklet_rival`` stays a rival for ``chain_gap_s``
            after its track ends, and a tracklet too young to be compared (fewer than
            ``rival_min_common`` moments with the tag) counts as a rival while its mean
            distance so far passes the ratio test (the person beside the carrier, just
            appeared or back under a new track id after a cut). Offline every tracklet
            is compared over the whole recording, so this is not needed (but see
            ``rival_span_s``).
            Default True (privacy first; it costs online recall, see docs/RESULTS.md at 39cc3c2).
        rival_span_s: Offline: a ``tracklet_rival`` counts at every frame from this long
            before its track's first row to this long after its last, not only at the
            frames where it has a row. A rival's track has no row where the person was
            missed for a few frames, and none in the short gaps where the tracker cut it
            (the same person, just before or after under another id): the person beside
            the carrier (or the carrier, beside whoever got the tag) is still there. None:
            only frames with a row (session 7's rule). Default 0.5 s.
        rival_hold_s: Online: a tracklet masked as ``tracklet_rival`` stays masked (same
            reason) until no rival has counted for this long. The rival relation is
            re-judged at every solve, and near its threshold it can lapse for a frame or
            two while the person beside the carrier is still there; without the hold such
            a lapse revealed whoever had the tag for those frames. None: no hold (session
            7's rule). Default 1.0 s.
        rival_cost_factor: A tracklet whose cost with the tag over all its valid moments
            (offline the whole recording, online the window) exceeds this times ``c_th``
            is no ``tracklet_rival``: it cannot be the carrier, however near it came
            for a while. Default 1.5; None: every tracklet can be a rival (measured:
            held-out offline recall 0.596 without, 0.616 with, misidentification at
            most 1.17% and 0.92%; docs/RESULTS.md at 39cc3c2).
        away_window_s: Online: mask a revealed row (``tag_away``) while its tracklet's
            moments with the tag over the last ``away_window_s`` up to the frame have a
            mean distance above ``away_factor * c_th`` (the tag is not near this person
            now: a track that switched to the person beside the carrier is masked within
            a few frames). Default 1.0 s (held out at delay 0: recall 0.174 -> 0.160,
            misidentified boxes 0.70% -> 0.50% of those revealed, the worst case 5.2% ->
            1.6%; docs/RESULTS.md at 39cc3c2); offline see ``away_factor_offline``. None: off
            (online and offline).
        away_factor: See ``away_window_s``. Default 1.0.
        away_factor_offline: Offline: mask a revealed row (``tag_away``) where its
            tracklet's valid moments with the tag within ``away_window_s / 2`` of the row
            (the window centred on it) have a mean distance above this times ``c_th``:
            the tracklet as a whole fits the tag, but around this row the tag is
            clearly not near it (a track that switched people for the rest of it). On
            the real PETS video (``benchmarks/pets_layouts.py``, eight tag layouts) the
            revealed boxes of another person offline halved for about a point of recall;
            on the simulator, whose tracks switch far less, about a point of recall.
            1.0 and 1.25 masked more of both (docs/RESULTS.md at 39cc3c2). Default 1.5; None: off
            (as before session 6).
        stale_u_factor: For ``tag_stale``, a tag reading counts (the tag is still being
            read and its carrier checked) if it came from a measurement and its
            covariance's largest eigenvalue is at most this times ``u_th``; None: any
            measured reading counts. Default 1.0: ``u_th`` itself, as for the moments, so
            a revealed track is masked once its tag has been too uncertain to check it
            for ``max_tag_gap_s``. Measured with 2.0 (``benchmarks/configs/
            stale_u_factor_2.json``): held-out online recall 0.160 -> 0.190, but the
            misidentified boxes 0.50% -> 0.91% of those revealed (worst case 1.6% ->
            2.1%): a tracker identity switch while the tag is uncertain then goes
            unchecked (``tag_away`` sees no valid moment). Privacy first.
        alternative_margin: An assigned tracklet has no ``tracklet_rival`` when its lead
            over every alternative (:func:`alternative_lead`: summed over its moments, by
            how much it was distinguishably closer to the tag than the closest other
            tracklet present, that capped at ``alternative_cap``) is at least this: a
            person who walked beside the carrier for a while cannot explain the tag over
            the carrier's whole track. Default 10 (at most 0.25 per moment with the
            defaults: 40 clearly separated moments or more); None: off.
        alternative_cap: The cap of the alternative's distance in the lead (what no one
            near, or the carrier untracked, scores). Default 1.5.
        chain_lead: Offline: the lead that ``alternative_margin`` asks of a tracklet is
            that of its whole chain (:func:`chain_labels`: the fragments of the tag joined
            by unambiguous chain links, each with ``c <= c_th`` and at least
            ``chain_min_moments`` moments, assigned or not, their leads summed, negative
            ones included):
            one person's track cut into fragments is judged over all of it, as an uncut
            track would be. Default True; False: each fragment alone.
        isolated_unverified_s: Online: a row that ``tag_stale`` would mask only because
            its tag's states are too uncertain (its readings go on: a measured reading
            within ``max_tag_gap_s``) stays revealed for up to this long after the
            tracklet's last valid moment with the tag, as long as no other tracked
            person came into contact with it since that moment and the track has not
            missed a frame (``contact_head_sizes``): without a detection near its own the
            tracker cannot have switched it to someone else. Default 10 s; None: off.
        contact_head_sizes: Two rows of a frame are in contact when their heads' centres
            are less than this many head sizes apart (the larger of the two; a row
            without a head box: its box's top centre, head size the box height over
            7.8; :func:`head_points`). Default 1.0 (the person tracker's association gate
            is well inside one head size).
        reacquire_gap_s: Online: a track that went unseen for longer than this and is
            seen again may have been picked up on someone else (the tracker coasted and
            re-associated): its rows are masked (``tag_away``) for ``away_window_s``
            after it reappears and until it has a valid moment with the tag since then
            (only with ``away_window_s`` set; a gap counts only beyond 1.5 frame
            intervals, for slow streams). Default 0.5 s (on the PETS video a track
            switched to another person after 1 s unseen and was shown for a second);
            None: no such rule.
        lead_admit: A pair below ``min_evidence`` (with ``c <= c_th`` and at least
            ``min_common_moments`` moments; online in the window) is still a variable of
            the program when the tracklet's lead over everyone else present
            (:func:`alternative_lead`, alternatives capped at ``lead_admit_cap``, moments
            with no one else in the frame adding nothing) reaches this: a track that
            stayed distinguishably closer to the tag than the other people seen, however
            short or marginal its fit. Default 15 (with 5 misidentification rose on
            development scenes; see docs/RESULTS.md at 39cc3c2); None: evidence only.
        lead_admit_cap: The cap of the alternative for ``lead_admit``. Default 3.0
            (a person 3 Mahalanobis units from the tag is told apart at once).
        moment_period_s: Moments are the frames of a grid of this period
            (:func:`~optincam.matching.costs.moment_frames`): every count above that is
            made of moments (``min_common_moments``, ``min_evidence``, the leads,
            ``rival_min_common``, ``chain_min_moments``) then means the same time at any
            frame rate (the thresholds were set at 10 fps, where every frame is a
            moment; at 30 fps without the grid they were reached in a third of the time
            with the same few tag readings, and more wrong people were shown). Default
            0.1 s; None: every frame.
        overlap_tolerance_s: Two tracklets may share a tag where they overlap in time by
            at most this long (the paper's Eq. 4 forbids any overlap: 0). The tracker
            sometimes starts a person's new track a few frames before it ends the old
            one (the old one drifting off, or a second box on the same person), and
            then the program must drop one of the carrier's two fragments. Where two
            tracklets of one tag overlap, their rows in the overlap (padded by
            ``rival_span_s``) are masked as ``tag_shared``: one of the two boxes may be
            on someone else. Each of the two must still pass ``min_evidence`` by
            itself: chains link only fragments that start after the previous one ended
            (through an overlapping link a bystander's weak track that ended where the
            carrier's began borrowed its evidence and was shown). Default 1.5 s (offline
            recall up on the development and held-out scenes, misidentification
            unchanged; docs/RESULTS.md at 39cc3c2); 0: the paper's rule.
        chain_min_lead: A pair below ``min_evidence`` on its own that reaches it only
            through its chain (``chain_gap_s``) is a variable only where the fragment's
            own lead over everyone else present (:func:`alternative_lead`, as for
            ``alternative_margin``: alternatives capped at ``alternative_cap``) is at
            least this. The chain says the fragment continues the carrier's track; a
            fragment that someone else present was closer to the tag than is more likely
            to have begun on the person beside the carrier (the carrier untracked for a
            moment after a cut, the new track picked up on whoever was there). A pair
            that ``lead_admit`` admits stays a variable (by its own lead test). Online
            (the chain ending in the fragment). Default 0 (session 12); None: off.
        chain_min_lead_offline: The same offline (the chain through the fragment, whose
            successors count only where one holds ``min_evidence`` of its own). Default
            None: off. With 0, held out without the video, offline recall 0.617 ->
            0.595 for 133 -> 120 wrong boxes of about 39,000 revealed (worst case 1.03%
            -> 0.68%; the hazard is real, ``tests/matching/test_matching_online.py``),
            where the misidentification goal is met without it (docs/RESULTS.md at 39cc3c2). When
            set, the carrier model's rows that are sure only through a link between
            tracklets (``carrier_hmm.link_window_s``) need the same lead.
        carrier_hmm: Offline, the carrier model of :mod:`~optincam.matching.carrier_hmm`
            over the rules' decisions (the module docstring lists every condition): a
            row they mask as ``unassigned`` or ``tracklet_rival`` is revealed where
            exactly one tag's posterior reaches ``reveal_posterior``, a row they reveal is
            masked (``tag_rival``) where another tag's does. None: the rules alone
            (session 12; ``benchmarks/configs/carrier_hmm_off.json``). Not used online.
    """

    min_common_moments: int = 20
    default_ground_var_m2: float = 0.1
    max_interp_gap_s: float = 1.0
    max_tag_gap_s: float = 1.0
    objective_eps: float = 1e-3
    ambiguity_ratio: float = 1.25
    ambiguity_floor: float = 1.0
    check_tracklet_rivals: bool = True
    check_moment_ambiguity: bool = False
    confidence_half_moments: float = 20.0
    confidence_ref_factor: float = 3.0
    formulation: str = "clique"
    solver: str = "auto"
    online_window_s: float = 15.0
    smoothed_tags: bool | str = True
    max_moment_distance: float = math.inf
    objective: str = "evidence"
    min_evidence: float = 30.0
    rival_margin: float | None = None
    rival_min_common: int = 10
    chain_gap_s: float = 1.0
    chain_min_moments: int = 10
    chain_unique: bool = True
    chain_both_ways: bool = True
    scale_sd: float = 0.0
    chain_jump_m: float = 1.0
    chain_speed_mps: float = 1.5
    velocity_sd_mps: float | None = 0.4
    velocity_half_s: float = 1.0
    online_velocity: bool | str = "auto"
    rival_persists: bool = True
    rival_cost_factor: float | None = 1.5
    away_window_s: float | None = 1.0
    away_factor: float = 1.0
    away_factor_offline: float | None = 1.5
    stale_u_factor: float | None = 1.0
    isolated_unverified_s: float | None = 10.0
    alternative_margin: float | None = 10.0
    alternative_cap: float = 1.5
    rival_span_s: float | None = 0.5
    rival_hold_s: float | None = 1.0
    chain_lead: bool = True
    lead_admit: float | None = 15.0
    lead_admit_cap: float = 3.0
    contact_head_sizes: float = 1.0
    reacquire_gap_s: float | None = 0.5
    moment_period_s: float | None = 0.1
    overlap_tolerance_s: float = 1.5
    chain_min_lead: float | None = 0.0
    chain_min_lead_offline: float | None = None
    carrier_hmm: CarrierHmmConfig | None = CarrierHmmConfig()

    def __post_init__(self) -> None:
        if int(self.min_common_moments) < 1:
            raise ValueError("min_common_moments must be >= 1")
        for name in ("default_ground_var_m2", "max_interp_gap_s", "max_tag_gap_s",
                     "objective_eps", "confidence_ref_factor", "online_window_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        if not (float(self.ambiguity_ratio) >= 1.0):
            raise ValueError("ambiguity_ratio must be >= 1")
        if not (float(self.ambiguity_floor) >= 0):
            raise ValueError("ambiguity_floor must be >= 0")
        if float(self.confidence_half_moments) < 0:
            raise ValueError("confidence_half_moments must be >= 0")
        if self.lead_admit is not None and not (math.isfinite(float(self.lead_admit))
                                                and float(self.lead_admit) > 0):
            raise ValueError(f"lead_admit must be > 0 or None, got {self.lead_admit}")
        if not (math.isfinite(float(self.lead_admit_cap)) and float(self.lead_admit_cap) > 0):
            raise ValueError(f"lead_admit_cap must be > 0, got {self.lead_admit_cap}")
        if self.reacquire_gap_s is not None and not (
                math.isfinite(float(self.reacquire_gap_s)) and float(self.reacquire_gap_s) >= 0):
            raise ValueError(f"reacquire_gap_s must be >= 0 or None, got {self.reacquire_gap_s}")
        if self.formulation not in ("clique", "pairwise"):
            raise ValueError(f"unknown formulation {self.formulation!r}")
        if self.solver not in ("auto", "lp_first", "milp"):
            raise ValueError(f"unknown solver {self.solver!r}")
        if self.objective not in ("inverse_cost", "evidence"):
            raise ValueError(f"unknown objective {self.objective!r}")
        for name in ("min_evidence", "chain_gap_s", "max_moment_distance",
                     "overlap_tolerance_s"):
            if not float(getattr(self, name)) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("moment_period_s", "rival_span_s", "rival_hold_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(float(v)) and float(v) >= 0):
                raise ValueError(f"{name} must be finite and >= 0 or None, got {v}")
        if self.online_velocity not in (True, False, "auto"):
            raise ValueError(f"online_velocity must be true, false or 'auto', got "
                             f"{self.online_velocity!r}")
        if self.velocity_sd_mps is not None and not float(self.velocity_sd_mps) > 0:
            raise ValueError(f"velocity_sd_mps must be > 0 or None, got {self.velocity_sd_mps}")
        if not float(self.velocity_half_s) > 0:
            raise ValueError(f"velocity_half_s must be > 0, got {self.velocity_half_s}")
        for name in ("scale_sd", "chain_jump_m", "chain_speed_mps"):
            if not float(getattr(self, name)) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if int(self.rival_min_common) < 1 or int(self.chain_min_moments) < 1:
            raise ValueError("rival_min_common and chain_min_moments must be >= 1")
        if self.away_window_s is not None and not (math.isfinite(float(self.away_window_s))
                                                   and float(self.away_window_s) > 0):
            raise ValueError(f"away_window_s must be > 0 or None, got {self.away_window_s}")
        if self.stale_u_factor is not None and not float(self.stale_u_factor) > 0:
            raise ValueError(f"stale_u_factor must be > 0 or None, got {self.stale_u_factor}")
        if self.isolated_unverified_s is not None and not float(
                self.isolated_unverified_s) > 0:
            raise ValueError(f"isolated_unverified_s must be > 0 or None, got "
                             f"{self.isolated_unverified_s}")
        if self.alternative_margin is not None and not float(self.alternative_margin) >= 0:
            raise ValueError(f"alternative_margin must be >= 0 or None, got "
                             f"{self.alternative_margin}")
        if not float(self.alternative_cap) > 0:
            raise ValueError(f"alternative_cap must be > 0, got {self.alternative_cap}")
        if not float(self.contact_head_sizes) >= 0:
            raise ValueError(f"contact_head_sizes must be >= 0, got {self.contact_head_sizes}")
        if not float(self.away_factor) > 0:
            raise ValueError(f"away_factor must be > 0, got {self.away_factor}")
        if self.away_factor_offline is not None and not float(self.away_factor_offline) > 0:
            raise ValueError(f"away_factor_offline must be > 0 or None, got "
                             f"{self.away_factor_offline}")
        if self.rival_cost_factor is not None and not float(self.rival_cost_factor) > 0:
            raise ValueError(f"rival_cost_factor must be > 0 or None, got "
                             f"{self.rival_cost_factor}")
        if self.rival_margin is not None and not float(self.rival_margin) >= 0:
            raise ValueError(f"rival_margin must be >= 0 or None, got {self.rival_margin}")
        for name in ("chain_min_lead", "chain_min_lead_offline"):
            v = getattr(self, name)
            if v is not None and not math.isfinite(float(v)):
                raise ValueError(f"{name} must be finite or None, got {v}")
        if self.smoothed_tags not in (True, False, "filtered_cov", "mean_cov"):
            raise ValueError(f"unknown smoothed_tags {self.smoothed_tags!r}")


# ------------------------------------------------------------------ shared judgement


def evidence(cost: np.ndarray, n: np.ndarray, c_th: float) -> np.ndarray:
    """``n (c_th - c)``: the summed margin of a pair's moments below ``c_th`` (0 where the
    cost is not finite)."""
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(cost), n * (c_th - cost), 0.0)


def chain_link_pairs(start: np.ndarray, end: np.ndarray, gap_s: float,
                     first_xy: np.ndarray | None = None, last_xy: np.ndarray | None = None,
                     jump_m: float = math.inf, speed_mps: float = 0.0
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The chain links ``(p, j)`` (index arrays): tracklet ``j`` may continue ``p`` in a
    chain: it starts at most ``gap_s`` after ``p`` ended and, with ``first_xy`` /
    ``last_xy`` (each tracklet's first and last ground position) and a finite
    ``jump_m``, within ``jump_m + speed_mps * gap`` of where ``p`` stopped (a tracklet
    without positions links nothing). Found by sorting start times: work and memory grow
    with the links, not with the square of the tracklets."""
    start = np.asarray(start, float)
    end = np.asarray(end, float)
    if gap_s <= 0 or len(start) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.argsort(start, kind="stable")
    s = start[order]
    lo = np.searchsorted(s, end, side="right")           # start > end
    # a little beyond end + gap (rounding), then the exact test of the definition
    slack = 1e-9 * (1.0 + np.abs(end) + gap_s)
    hi = np.searchsorted(s, end + gap_s + slack, side="right")
    count = np.maximum(hi - lo, 0)
    p = np.repeat(np.arange(len(start)), count)
    offs = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    j = order[np.repeat(lo, count) + offs]
    gap = start[j] - end[p]
    keep = (p != j) & (gap > 0) & (gap <= gap_s)
    p, j, gap = p[keep], j[keep], gap[keep]
    if first_xy is not None and last_xy is not None and math.isfinite(jump_m):
        d = np.linalg.norm(np.asarray(last_xy, float)[p] - np.asarray(first_xy, float)[j],
                           axis=1)
        with np.errstate(invalid="ignore"):
            near = d <= jump_m + speed_mps * gap
        p, j = p[near], j[near]
    return p, j


def plausible_links(start: np.ndarray, end: np.ndarray, ok: np.ndarray, gap_s: float,
                    first_xy: np.ndarray | None = None, last_xy: np.ndarray | None = None,
                    jump_m: float = math.inf, speed_mps: float = 0.0, unique: bool = False
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The chain links between plausible fragments of each tag.

    Args:
        start, end: (J,) first and last time of each tracklet.
        ok: (K, J) bool, the pairs that may be part of a chain.
        gap_s, first_xy, last_xy, jump_m, speed_mps: The link gate (:func:`chain_link_pairs`).
        unique: Keep a link for a tag only where the fragment has no other plausible
            predecessor and its predecessor no other plausible successor.

    Returns:
        ``(p, j, valid)``: (P,) predecessor and successor columns of every link valid for
        some tag, and (K, P) bool, for which tags.
    """
    K, J = ok.shape
    p, j = chain_link_pairs(start, end, gap_s, first_xy, last_xy, jump_m, speed_mps)
    valid = ok[:, p] & ok[:, j]  # (K, P): a link between two plausible fragments of a tag
    if unique and len(p):
        n_out = np.zeros((K, J), np.int64)
        n_in = np.zeros((K, J), np.int64)
        for i in range(K):
            n_out[i] = np.bincount(p, weights=valid[i], minlength=J)
            n_in[i] = np.bincount(j, weights=valid[i], minlength=J)
        valid &= (n_out[:, p] == 1) & (n_in[:, j] == 1)
    keep = valid.any(axis=0)
    return p[keep], j[keep], valid[:, keep]


def chain_evidence(ev: np.ndarray, ok: np.ndarray, start: np.ndarray, end: np.ndarray,
                   gap_s: float, first_xy: np.ndarray | None = None,
                   last_xy: np.ndarray | None = None, jump_m: float = math.inf,
                   speed_mps: float = 0.0, unique: bool = False,
                   both_ways: bool = False, anchor: float | None = None) -> np.ndarray:
    """Per pair, the largest evidence of a chain of the tag's plausible fragments (``ok``)
    through it.

    A chain is a sequence of fragments of one tag, each starting at most ``gap_s`` after
    the previous one ended and, with ``first_xy`` / ``last_xy`` (each tracklet's first and
    last ground position), within ``jump_m + speed_mps * gap`` of where it stopped (one
    person's track cut into fragments; a tracklet without positions links nothing). Only
    fragments with ``ok[i, j]`` take part. The evidence of a chain is the sum of its
    fragments' ``ev`` (negative parts count as 0 beyond the fragment itself).

    Args:
        ev: (K, J) evidence of each pair.
        ok: (K, J) bool, the pairs that may be part of a chain.
        start, end: (J,) first and last time of each tracklet.
        gap_s, first_xy, last_xy, jump_m, speed_mps: The link gate (:func:`chain_link_pairs`).
        unique: Only links without an alternative count: for the tag, the fragment has
            no other plausible predecessor and its predecessor no other plausible
            successor (where two fragments could continue one, or one could continue two,
            the tag cannot tell which one is the carrier's: neither link counts).
        both_ways: The best chain *through* the fragment (its predecessors and its
            successors; offline, where the whole recording is known) instead of the best
            chain ending in it.
        anchor: With ``both_ways``, the successors count only where one of them (along
            the links) has at least this evidence on its own: a weak fragment may lean on
            what follows it only if that holds a fragment strong enough by itself (two
            weak fragments of someone else near the tag, one after the other, do not
            reveal the first). None: always. Exact with ``unique`` (chains are then
            paths); without it the best successor branch counts once any branch is
            anchored.

    Returns:
        (K, J) chain evidence, ``ev`` where a fragment has no link (or ``ok`` is False).
    """
    K, J = ev.shape
    out = ev.copy()
    if gap_s <= 0 or J == 0 or K == 0:
        return out
    p, j, valid = plausible_links(start, end, ok, gap_s, first_xy, last_xy, jump_m,
                                  speed_mps, unique)
    if len(p) == 0:
        return out

    def sweep(src: np.ndarray, dst: np.ndarray, order_key: np.ndarray) -> np.ndarray:
        # best[:, dst] = ev + max(0, max over valid links of best[:, src]), in an order
        # where every src is final before its dst (start order backwards in time).
        best = ev.copy()
        o = np.lexsort((dst, order_key[dst]))
        src, dst, val = src[o], dst[o], valid[:, o]
        bounds = np.flatnonzero(np.r_[True, dst[1:] != dst[:-1], True])
        for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):
            prev = np.where(val[:, a:b], best[:, src[a:b]], -np.inf).max(axis=1)
            d = dst[a]
            best[:, d] = ev[:, d] + np.maximum(prev, 0.0)
        return best

    back = sweep(p, j, np.asarray(start, float))
    if not both_ways:
        return np.where(ok, back, out)
    fwd = sweep(j, p, -np.asarray(end, float))
    through = back + fwd - ev
    if anchor is not None:
        # anchored[:, q]: some fragment after q along the links has ev >= anchor; swept
        # in descending end time, so every successor is final before its predecessor
        strong = ok & (ev >= anchor)
        anchored = np.zeros((K, J), bool)
        o = np.lexsort((p, -np.asarray(end, float)[p]))
        for q, nxt, v in zip(p[o].tolist(), j[o].tolist(), valid[:, o].T, strict=True):
            anchored[:, q] |= v & (strong[:, nxt] | anchored[:, nxt])
        through = np.where(anchored, through, back)
    return np.where(ok, through, out)


def chain_fragments(cost: np.ndarray, n: np.ndarray, c_th: float, min_moments: int
                    ) -> np.ndarray:
    """(K, J) bool: the pairs that may be part of a chain (``c <= c_th`` with at least
    ``min_moments`` valid moments)."""
    return np.isfinite(cost) & (cost <= c_th) & (n >= min_moments)


def chain_labels(ok: np.ndarray, start: np.ndarray, end: np.ndarray, gap_s: float,
                 first_xy: np.ndarray | None = None, last_xy: np.ndarray | None = None,
                 jump_m: float = math.inf, speed_mps: float = 0.0) -> np.ndarray:
    """Per tag, the chain of each plausible fragment.

    A chain is the connected set of the tag's plausible fragments (``ok``) joined by
    unambiguous links (:func:`plausible_links` with ``unique``: no other plausible
    predecessor or successor), so each fragment is in exactly one chain (alone if it has
    no such link).

    Args:
        ok: (K, J) bool, the pairs that may be part of a chain.
        start, end, gap_s, first_xy, last_xy, jump_m, speed_mps: The link gate
            (:func:`chain_link_pairs`).

    Returns:
        (K, J) int: a chain label per pair (fragments of one tag with the same label are
        one chain), -1 where not ``ok``.
    """
    from scipy.sparse.csgraph import connected_components

    K, J = ok.shape
    labels = np.where(ok, np.arange(J)[None, :], -1)
    if K == 0 or J == 0 or gap_s <= 0:
        return labels
    p, j, valid = plausible_links(start, end, ok, gap_s, first_xy, last_xy, jump_m,
                                  speed_mps, unique=True)
    for i in range(K):
        v = valid[i]
        if v.any():
            g = sp.coo_matrix((np.ones(int(v.sum())), (p[v], j[v])), shape=(J, J))
            labels[i] = np.where(ok[i], connected_components(g, directed=False)[1], -1)
    return labels


def chain_sums(values: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(K, J) per pair the sum of ``values`` (K, J) over its chain (``labels`` from
    :func:`chain_labels`); ``values`` where the label is -1."""
    out = np.array(values, dtype=float, copy=True)
    for i in range(len(labels)):
        m = labels[i] >= 0
        if m.any():
            total = np.bincount(labels[i][m], weights=out[i][m])
            out[i][m] = total[labels[i][m]]
    return out


def end_positions(tracklets: Tracklets, row_track: np.ndarray, n_tracks: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(J, 2) first and (J, 2) last finite ground position of each tracklet (NaN: none)."""
    first = np.full((n_tracks, 2), np.nan)
    last = np.full((n_tracks, 2), np.nan)
    ok = np.isfinite(tracklets.xy_world_m).all(1)
    r = np.flatnonzero(ok)
    if len(r) == 0:
        return first, last
    order = r[np.lexsort((tracklets.t_s[r], row_track[r]))]
    col = row_track[order]
    is_first = np.r_[True, col[1:] != col[:-1]]
    is_last = np.r_[col[1:] != col[:-1], True]
    first[col[is_first]] = tracklets.xy_world_m[order[is_first]]
    last[col[is_last]] = tracklets.xy_world_m[order[is_last]]
    return first, last


def pair_weights(cost: np.ndarray, n: np.ndarray, c_th: float, config: MatchingConfig,
                 start: np.ndarray | None = None, end: np.ndarray | None = None,
                 first_xy: np.ndarray | None = None, last_xy: np.ndarray | None = None,
                 both_ways: bool = False, admitted: np.ndarray | None = None,
                 lead: Callable[[], np.ndarray] | None = None,
                 min_lead: float | None = None) -> np.ndarray | None:
    """Objective weights of the pairs: None for the paper's ``1 / c``; ``"evidence"``:
    :func:`evidence`. Pairs below ``config.min_evidence`` get weight 0 (no variable); with
    ``config.chain_gap_s`` the evidence of a pair's best chain of fragments counts
    (:func:`chain_evidence`, gated by ``config.chain_jump_m`` and
    ``config.chain_speed_mps`` where first and last ground positions are given, only
    unambiguous links with ``config.chain_unique``) for that minimum: with ``both_ways``
    (offline) the best chain through the fragment, its successors counting where they
    hold a fragment with ``config.min_evidence`` of its own; else the best chain ending
    in it. ``admitted`` (K, J) bool: pairs that are variables whatever their evidence
    (``config.lead_admit``). ``lead``: a function giving each pair's (K, J)
    :func:`alternative_lead` (:func:`pair_leads`; called only where some pair needs it);
    with ``min_lead``, a pair that reaches ``min_evidence`` only through its chain must also
    have at least that lead (``config.chain_min_lead`` online,
    ``config.chain_min_lead_offline`` offline)."""
    ev = evidence(cost, n, c_th)
    ev_min = ev
    if config.chain_gap_s > 0 and start is not None and end is not None:
        ok = chain_fragments(cost, n, c_th, config.chain_min_moments)
        ev_min = np.where(ok, chain_evidence(np.where(ok, ev, 0.0), ok, start, end,
                                             config.chain_gap_s, first_xy, last_xy,
                                             config.chain_jump_m, config.chain_speed_mps,
                                             unique=config.chain_unique,
                                             both_ways=both_ways,
                                             anchor=config.min_evidence),
                          ev)
    if config.objective == "inverse_cost":
        if config.min_evidence <= 0:
            return None
        with np.errstate(divide="ignore"):
            w = 1.0 / np.maximum(cost, config.objective_eps)
    else:
        w = ev
    keep = ev_min >= config.min_evidence
    if lead is not None and min_lead is not None:
        by_chain = keep & (ev < config.min_evidence)
        if by_chain.any():
            keep &= ~by_chain | (lead() >= min_lead)
    if admitted is not None:
        keep = keep | admitted
    return np.where(keep, w, 0.0)


def overlap_intervals(start: np.ndarray, end: np.ndarray, tolerance_s: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The tracklets' intervals for the overlap constraint (Eq. 4) with a tolerance.

    Each interval loses ``tolerance_s / 2`` at both ends (one shorter than
    ``tolerance_s`` becomes its midpoint), so two intervals longer than the tolerance
    share a point exactly when the originals overlap by at least ``tolerance_s``.

    Args:
        start, end: (J,) first and last time of each tracklet.
        tolerance_s: The overlap two tracklets of one tag may have; 0: the originals.

    Returns:
        ``(start, end)``: (J,) each.
    """
    start = np.asarray(start, float)
    end = np.asarray(end, float)
    if tolerance_s <= 0:
        return start, end
    mid = 0.5 * (start + end)
    half = 0.5 * float(tolerance_s)
    return np.minimum(start + half, mid), np.maximum(end - half, mid)


def shared_rows(t: np.ndarray, row_track: np.ndarray, row_tag: np.ndarray,
                start: np.ndarray, end: np.ndarray, pad_s: float) -> np.ndarray:
    """Rows of tracklets that share their tag with another tracklet at the same time.

    Args:
        t: (R,) row times.
        row_track: (R,) tracklet column of each row.
        row_tag: (R,) assigned tag of each row's tracklet, -1 for none.
        start, end: (J,) first and last time of each tracklet.
        pad_s: The overlap is widened by this on both sides.

    Returns:
        (R,) bool: the row's tracklet and another one assigned to the same tag both span
        it (within ``pad_s``).
    """
    out = np.zeros(len(t), bool)
    for i in np.unique(row_tag[row_tag >= 0]).tolist():
        a = np.unique(row_track[row_tag == i])
        if len(a) < 2:
            continue
        s, e = start[a], end[a]
        lo = np.maximum(s[:, None], s[None, :]) - pad_s
        hi = np.minimum(e[:, None], e[None, :]) + pad_s
        ov = np.maximum(s[:, None], s[None, :]) <= np.minimum(e[:, None], e[None, :])
        np.fill_diagonal(ov, False)
        for p, q in zip(*np.nonzero(np.triu(ov)), strict=True):
            for c in (a[p], a[q]):
                r = np.flatnonzero(row_track == c)
                out[r[(t[r] >= lo[p, q]) & (t[r] <= hi[p, q])]] = True
    return out


def _judge_tracklets(cost: np.ndarray, n: np.ndarray, tag_of: np.ndarray, c_th: float,
                     config: MatchingConfig) -> tuple[np.ndarray, np.ndarray]:
    """Confidence and tag-rivalry of assigned tracklets.

    Args:
        cost: (K, S) costs (inf where no valid moment).
        n: (K, S) valid-moment counts.
        tag_of: (S,) assigned tag index, -1 for none.
        c_th: The cost threshold.
        config: Settings.

    Returns:
        ``(confidence, tag_rival)``: (S,) floats (0 where unassigned) and (S,) bool.
    """
    S = len(tag_of)
    conf = np.zeros(S)
    rival = np.zeros(S, bool)
    a = np.nonzero(tag_of >= 0)[0]
    if len(a) == 0:
        return conf, rival
    ti = tag_of[a]
    c = cost[ti, a]
    other = np.where(n[:, a] >= config.min_common_moments, cost[:, a], np.inf)
    other[ti, np.arange(len(a))] = np.inf
    c_alt = other.min(axis=0) if len(other) else np.full(len(a), np.inf)
    rival[a] = c_alt < config.ambiguity_ratio * np.maximum(c, config.ambiguity_floor)
    ref = np.minimum(c_alt, config.confidence_ref_factor * c_th)
    na = n[ti, a].astype(np.float64)
    margin = np.clip(1.0 - c / np.maximum(ref, 1e-12), 0.0, 1.0)
    conf[a] = margin * na / (na + config.confidence_half_moments)
    return conf, rival


def _rival_matrix(frame_idx: np.ndarray, col: np.ndarray, dist: np.ndarray, n_frames: int,
                  n_cols: int, assigned: np.ndarray, min_common: int, ratio: float,
                  floor: float, margin: float | None = None) -> np.ndarray:
    """Which tracklets are about as close to one tag as each assigned tracklet.

    Args:
        frame_idx: (M,) frame index of each valid moment with the tag.
        col: (M,) tracklet column of each moment.
        dist: (M,) the moment's distance to the tag.
        n_frames: Number of frames (rows of the dense form).
        n_cols: Number of tracklet columns.
        assigned: (A,) columns assigned to the tag.
        min_common: Fewest common moments for a comparison.
        ratio: The ambiguity ratio.
        floor: The ambiguity floor.

    Returns:
        (A, n_cols) bool: ``rival[a, j]``: over their >= min_common common moments,
        tracklet ``j``'s mean distance is below ``ratio * max(m, floor)``, ``m`` that of
        ``assigned[a]``.
    """
    A = len(assigned)
    if A == 0 or len(dist) == 0:
        return np.zeros((A, n_cols), bool)
    ones = np.ones(len(dist))
    if n_frames * n_cols <= 2_000_000:
        Dm = np.zeros((n_frames, n_cols))
        Dm[frame_idx, col] = dist
        V = np.zeros((n_frames, n_cols))
        V[frame_idx, col] = 1.0
        Da, Va = Dm[:, assigned], V[:, assigned]
        own = Da.T @ V          # (A, J): sum of a's distances over common moments
        theirs = Va.T @ Dm      # (A, J): sum of j's distances over common moments
        common = Va.T @ V
    else:
        Dm = sp.csc_matrix((dist, (frame_idx, col)), shape=(n_frames, n_cols))
        V = sp.csc_matrix((ones, (frame_idx, col)), shape=(n_frames, n_cols))
        Da, Va = Dm[:, assigned], V[:, assigned]
        own = (Da.T @ V).toarray()
        theirs = (Va.T @ Dm).toarray()
        common = (Va.T @ V).toarray()
    if margin is None:
        out = (common >= min_common) & (theirs < ratio * np.maximum(own, floor * common))
    else:
        out = (common >= min_common) & (theirs - own < margin)
    out[np.arange(A), assigned] = False
    return out


def _span_presence(frame_t: np.ndarray, start: np.ndarray, end: np.ndarray, pad_s: float
                   ) -> sp.csr_matrix:
    """(F, J) 0/1: frame ``f`` lies within tracklet ``j``'s span padded by ``pad_s``
    (bounds included, with 1e-9 s of slack for the rounding of frame times)."""
    lo = np.searchsorted(frame_t, start - pad_s - 1e-9, side="left")
    hi = np.searchsorted(frame_t, end + pad_s + 1e-9, side="right")
    cnt = np.maximum(hi - lo, 0)
    cols = np.repeat(np.arange(len(start)), cnt)
    rows = np.repeat(lo, cnt) + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(frame_t), len(start)))


def head_points(xyxy: np.ndarray, head_xyxy: np.ndarray | None
                ) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) head centres and (N,) head sizes (``sqrt(w h)``) of person boxes: from the
    head box where there is one, else the box's top centre a fifteenth of its height down
    and a size of its height over 7.8 (a person is about 7.8 heads tall)."""
    h = xyxy[:, 3] - xyxy[:, 1]
    centre = np.column_stack([(xyxy[:, 0] + xyxy[:, 2]) / 2, xyxy[:, 1] + h / 15.0])
    size = h / 7.8
    if head_xyxy is not None:
        hb = np.asarray(head_xyxy, float)
        ok = np.isfinite(hb).all(1)
        centre[ok] = np.column_stack([(hb[ok, 0] + hb[ok, 2]) / 2, (hb[ok, 1] + hb[ok, 3]) / 2])
        size[ok] = np.sqrt(np.clip((hb[ok, 2] - hb[ok, 0]) * (hb[ok, 3] - hb[ok, 1]), 0, None))
    return centre, size


def alternative_lead(frame_idx: np.ndarray, col: np.ndarray, dist: np.ndarray, n_cols: int,
                     cap: float, ratio: float, floor: float, count_alone: bool = True
                     ) -> np.ndarray:
    """Per tracklet, by how much it stayed distinguishably closer to one tag than anyone
    else present.

    At each of the tracklet's valid moments the *alternative* ``a`` is the smallest
    distance of another tracklet in the same frame, capped at ``cap`` (nobody near, or the
    carrier untracked then). The moment adds ``a - ratio * max(own, floor)`` where that is
    positive (the others were told apart, as by the ratio rules), subtracts ``own - a``
    where someone else was closer, and adds nothing in between (as close as someone
    else: no evidence either way). No chain of other tracklets is closer to the tag than
    the closest one at each moment, so the lead bounds from below how far behind any
    other explanation of the tag over the tracklet's span falls.

    Args:
        frame_idx: (M,) frame index of each valid moment with the tag.
        col: (M,) tracklet column of each moment (at most one per tracklet and frame).
        dist: (M,) the moment's distance to the tag.
        n_cols: Number of tracklet columns.
        cap: The cap of the alternative (``MatchingConfig.alternative_cap``).
        ratio: The ambiguity ratio.
        floor: The ambiguity floor.
        count_alone: Whether a moment with no other tracklet in the frame counts (its
            alternative is then ``cap``); False: it adds nothing (no one to tell apart).

    Returns:
        (n_cols,) the lead of each tracklet (0 where it has no valid moment).
    """
    out = np.zeros(n_cols)
    if len(dist) == 0:
        return out
    if (np.diff(frame_idx) >= 0).all():
        order = np.arange(len(dist))
    else:
        order = np.argsort(frame_idx, kind="stable")
    f, d = frame_idx[order], dist[order]
    first = np.r_[True, f[1:] != f[:-1]]
    start = np.flatnonzero(first)
    grp = np.cumsum(first) - 1
    best = np.minimum.reduceat(d, start)
    is_best = d == best[grp]
    n_best = np.add.reduceat(is_best.astype(np.int64), start)
    second = np.minimum.reduceat(np.where(is_best, np.inf, d), start)
    second = np.where(n_best > 1, best, second)
    alt = np.minimum(np.where(is_best & (n_best[grp] == 1), second[grp], best[grp]), cap)
    gain = alt - ratio * np.maximum(d, floor)
    step = np.where(gain > 0, gain, np.where(alt < d, alt - d, 0.0))
    if not count_alone:
        n_frame = np.diff(np.r_[start, len(d)])
        step = np.where(n_frame[grp] > 1, step, 0.0)
    np.add.at(out, col[order], step)
    return out


def lead_admitted(moments: list[tuple[np.ndarray, np.ndarray, np.ndarray] | None],
                  gated: np.ndarray, n_cols: int, cols: np.ndarray, config: MatchingConfig
                  ) -> np.ndarray | None:
    """The pairs ``config.lead_admit`` makes variables whatever their evidence.

    Args:
        moments: Per tag its valid moments ``(frame index, column, distance)`` (None:
            none), as :func:`alternative_lead` takes them.
        gated: (K, C) costs of the candidate columns ``cols``, inf where not admissible.
        n_cols: Number of columns the moments refer to.
        cols: (C,) the candidate columns.
        config: ``lead_admit``, ``lead_admit_cap`` and the ambiguity settings.

    Returns:
        (K, C) bool: admissible pairs whose lead (alternatives capped at
        ``lead_admit_cap``, moments with no one else present counting nothing) reaches
        ``lead_admit``; None where ``lead_admit`` is off.
    """
    if config.lead_admit is None:
        return None
    lead = pair_leads(moments, n_cols, cols, config, config.lead_admit_cap, count_alone=False)
    return np.isfinite(gated) & (lead >= config.lead_admit)


def pair_leads(moments: list[tuple[np.ndarray, np.ndarray, np.ndarray] | None],
               n_cols: int, cols: np.ndarray, config: MatchingConfig,
               cap: float | None = None, count_alone: bool = True) -> np.ndarray:
    """(K, C) the :func:`alternative_lead` of every tag with the columns ``cols`` (0 where
    a tag has no valid moment).

    Args:
        moments: Per tag its valid moments ``(frame index, column, distance)`` (None:
            none).
        n_cols: Number of columns the moments refer to.
        cols: (C,) the columns wanted.
        config: The ambiguity settings.
        cap: The alternatives' cap (default ``config.alternative_cap``).
        count_alone: As for :func:`alternative_lead`.
    """
    cap = config.alternative_cap if cap is None else cap
    out = np.zeros((len(moments), len(cols)))
    for i, m in enumerate(moments):
        if m is not None:
            out[i] = alternative_lead(*m, n_cols, cap, config.ambiguity_ratio,
                                      config.ambiguity_floor, count_alone)[cols]
    return out


def away_rows(t: np.ndarray, row_track: np.ndarray, row_tag: np.ndarray,
              row_dist: np.ndarray, half_s: float, limit: float) -> np.ndarray:
    """Rows whose tracklet's valid moments with the row's tag within ``half_s`` of the
    row (same tracklet, the window centred on the row) have a mean distance above
    ``limit`` (False where the window has no valid moment or the row no tag).

    Args:
        t: (R,) row times.
        row_track: (R,) tracklet index of every row.
        row_tag: (R,) tag index of every row (-1: none).
        row_dist: (K, R) per-moment distances, NaN where not valid.
        half_s: Half the window, seconds.
        limit: Mean distance above which the row is away.

    Returns:
        (R,) bool.
    """
    out = np.zeros(len(t), bool)
    r = np.flatnonzero(row_tag >= 0)
    if len(r) == 0:
        return out
    r = r[np.lexsort((t[r], row_track[r]))]
    tt, g = t[r], row_track[r]
    d = row_dist[row_tag[r], r]
    ok = np.isfinite(d)
    # one sorted key: tracklets one after the other, far enough apart in "time"
    span = float(tt.max() - tt.min()) + 2.0 * half_s + 1.0
    _, grp = np.unique(g, return_inverse=True)
    key = grp * span + (tt - tt.min())
    # a little beyond half_s (the key's rounding), so rows exactly half_s apart count
    slack = 1e-9 * (1.0 + np.abs(key) + half_s)
    lo = np.searchsorted(key, key - half_s - slack, side="left")
    hi = np.searchsorted(key, key + half_s + slack, side="right")
    cs = np.concatenate([[0.0], np.cumsum(np.where(ok, d, 0.0))])
    cn = np.concatenate([[0], np.cumsum(ok)])
    n = cn[hi] - cn[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (cs[hi] - cs[lo]) / n
    out[r] = (n > 0) & (mean > limit)
    return out


def _recent(t_valid: np.ndarray, t_query: np.ndarray, max_gap_s: float) -> np.ndarray:
    """(m,) bool: a time in the sorted ``t_valid`` lies within ``max_gap_s`` of each query."""
    n = len(t_valid)
    if n == 0:
        return np.zeros(len(t_query), bool)
    hi = np.searchsorted(t_valid, t_query, side="left")
    d_hi = np.where(hi < n, t_valid[np.minimum(hi, n - 1)] - t_query, np.inf)
    d_lo = np.where(hi > 0, t_query - t_valid[np.maximum(hi - 1, 0)], np.inf)
    return np.minimum(d_lo, d_hi) <= max_gap_s


def _moment_ambiguous(dist: np.ndarray, row_tag: np.ndarray, ratio: float, floor: float
                      ) -> np.ndarray:
    """(m,) bool from (m, K) distances: another tag is below ``ratio * max(own, floor)``."""
    m = len(row_tag)
    out = np.zeros(m, bool)
    r = np.nonzero(row_tag >= 0)[0]
    if len(r) == 0 or dist.shape[1] < 2:
        return out
    own = dist[r, row_tag[r]]
    others = dist[r].copy()
    others[np.arange(len(r)), row_tag[r]] = np.nan
    with np.errstate(invalid="ignore"):
        near = np.nanmin(np.where(np.isfinite(others), others, np.inf), axis=1)
    out[r] = np.isfinite(own) & (near < ratio * np.maximum(own, floor))
    return out


def _identities(tracklets: Tracklets, tag_names: np.ndarray, conf: np.ndarray,
                reason: np.ndarray) -> Identities:
    revealed = reason == _R_OK
    tag = np.where(revealed, tag_names, "").astype(object)
    return Identities(frame=tracklets.frame, t_s=tracklets.t_s, track_id=tracklets.track_id,
                      xyxy=tracklets.xyxy, tag_id=tag, confidence=np.where(revealed, conf, 0.0),
                      extra={"mask_reason": np.asarray(REASONS, dtype=object)[reason]})


def _all_masked(tracklets: Tracklets, why: int) -> Identities:
    R = len(tracklets)
    return _identities(tracklets, np.full(R, "", object), np.zeros(R), np.full(R, why))


def _stale_bound(u_th: float, config: MatchingConfig) -> float:
    """Largest covariance eigenvalue of a reading that keeps its tag alive (``tag_stale``)."""
    return math.inf if config.stale_u_factor is None else config.stale_u_factor * u_th


def _valid_reading_times(t: np.ndarray, cov: np.ndarray, measured: np.ndarray, bound: float
                         ) -> np.ndarray:
    return t[measured & (max_eig_2x2(cov) <= bound)]


# --------------------------------------------------------------------------- offline


def match(tag_tracks: TagTracks, tracklets: Tracklets, params: MatchingParams | None,
          config: MatchingConfig = MatchingConfig(),
          camera_xy_m: np.ndarray | None = None) -> Identities:
    """Match a whole recording (offline): who is shown in every tracklet row.

    Args:
        tag_tracks: Filtered tag states on the camera clock (rows without a state are
            left out).
        tracklets: Tracked people with ground positions.
        params: The calibrated thresholds ``c_th``, ``u_th``; None masks everyone.
        config: Further settings.
        camera_xy_m: (2,) the camera centre's ground point, for the depth-scale fit
            (``config.scale_sd``); None: no fit.

    Returns:
        One identity row per tracklet row, in the same order, with an extra column
        ``mask_reason`` (see the module docstring).
    """
    R = len(tracklets)
    if params is None:
        return _all_masked(tracklets, _R_NOCAL)
    tag_tracks = tag_tracks.with_state()  # a reading without a state says nothing
    if R == 0 or len(tag_tracks) == 0:
        return _all_masked(tracklets, _R_UNASSIGNED)
    cfg = config
    pc = compute_costs(tag_tracks, tracklets, params.u_th, min_common=cfg.min_common_moments,
                       default_ground_var_m2=cfg.default_ground_var_m2,
                       max_interp_gap_s=cfg.max_interp_gap_s,
                       smoothed=cfg.smoothed_tags, max_moment_distance=cfg.max_moment_distance,
                       camera_xy_m=camera_xy_m, scale_sd=cfg.scale_sd,
                       velocity_sd_mps=cfg.velocity_sd_mps,
                       velocity_half_s=cfg.velocity_half_s,
                       moment_period_s=cfg.moment_period_s)
    K, J = pc.cost.shape
    t_rows = tracklets.t_s
    frame_t, frame_idx = np.unique(t_rows, return_inverse=True)
    gated = pc.gated(params.c_th)
    ends = end_positions(tracklets, pc.row_track, len(pc.track_ids))
    moments = []
    for i in range(K):
        valid = np.isfinite(pc.row_dist[i])
        moments.append((frame_idx[valid], pc.row_track[valid], pc.row_dist[i][valid])
                       if valid.any() else None)
    admitted = lead_admitted(moments, gated, J, np.arange(J), cfg)
    leads = partial(pair_leads, moments, J, np.arange(J), cfg)
    asg = solve_assignment(gated, *overlap_intervals(pc.start_s, pc.end_s,
                                                     cfg.overlap_tolerance_s), params.c_th,
                           eps=cfg.objective_eps, formulation=cfg.formulation,  # type: ignore[arg-type]
                           method=cfg.solver,  # type: ignore[arg-type]
                           weights=pair_weights(pc.cost, pc.n_common, params.c_th, cfg,
                                                pc.start_s, pc.end_s, *ends,
                                                both_ways=cfg.chain_both_ways,
                                                admitted=admitted, lead=leads,
                                                min_lead=cfg.chain_min_lead_offline))
    conf_t, tag_rival_t = _judge_tracklets(pc.cost, pc.n_common, asg.tag_of, params.c_th, cfg)
    row_tag = asg.tag_of[pc.row_track]
    reason = np.where(row_tag >= 0, _R_OK, _R_UNASSIGNED)
    assigned_rows = row_tag >= 0
    # Tag readings still coming (valid reading near in time).
    stale = np.zeros(R, bool)
    tag_data = [tag_arrays(tag_tracks, tid, cfg.smoothed_tags) for tid in pc.tag_ids]
    bound = _stale_bound(params.u_th, cfg)
    for i, (t, _, cov, measured) in enumerate(tag_data):
        r = np.nonzero(row_tag == i)[0]
        if len(r):
            ok = _recent(_valid_reading_times(t, cov, measured, bound), t_rows[r],
                         cfg.max_tag_gap_s)
            stale[r] = ~ok
    reason = np.where((reason == _R_OK) & stale, _R_STALE, reason)
    reason = np.where((reason == _R_OK) & tag_rival_t[pc.row_track], _R_TAGRIVAL, reason)
    if cfg.overlap_tolerance_s > 0:
        shared = shared_rows(t_rows, pc.row_track, row_tag, pc.start_s, pc.end_s,
                             float(cfg.rival_span_s or 0.0))
        reason = np.where((reason == _R_OK) & shared, _R_SHARED, reason)
    # Another tracklet in the same frame about as close to the tag.
    if cfg.check_tracklet_rivals and assigned_rows.any():
        F = int(frame_idx.max()) + 1
        if cfg.rival_span_s is None:
            present = sp.csr_matrix((np.ones(R), (frame_idx, pc.row_track)), shape=(F, J))
        else:
            present = _span_presence(frame_t, pc.start_s, pc.end_s,
                                     float(cfg.rival_span_s))
        rival_rows = np.zeros(R, bool)
        chains = None
        if cfg.chain_lead and cfg.chain_gap_s > 0 and cfg.alternative_margin is not None:
            chains = chain_labels(chain_fragments(pc.cost, pc.n_common, params.c_th,
                                                  cfg.chain_min_moments),
                                  pc.start_s, pc.end_s, cfg.chain_gap_s, *ends,
                                  cfg.chain_jump_m, cfg.chain_speed_mps)
        for i in range(K):
            a = np.nonzero(asg.tag_of == i)[0]
            if len(a) == 0 or moments[i] is None:
                continue
            fidx, cols, dist = moments[i]
            riv = _rival_matrix(fidx, cols, dist, F, J, a, cfg.rival_min_common,
                                cfg.ambiguity_ratio, cfg.ambiguity_floor, cfg.rival_margin)
            if cfg.rival_cost_factor is not None:
                riv &= ~(pc.cost[i] > cfg.rival_cost_factor * params.c_th)[None, :]
            if cfg.alternative_margin is not None and riv.any():
                lead = alternative_lead(fidx, cols, dist, J, cfg.alternative_cap,
                                        cfg.ambiguity_ratio, cfg.ambiguity_floor)
                if chains is not None:
                    lead = chain_sums(lead[None, :], chains[i:i + 1])[0]
                riv[lead[a] >= cfg.alternative_margin] = False
            if not riv.any():
                continue
            hits = (present @ sp.csr_matrix(riv.T.astype(np.float64))).toarray() > 0  # (F, A)
            col_of = np.full(J, -1)
            col_of[a] = np.arange(len(a))
            r = np.nonzero(row_tag == i)[0]
            rival_rows[r] = hits[frame_idx[r], col_of[pc.row_track[r]]]
        reason = np.where((reason == _R_OK) & rival_rows, _R_TRACKRIVAL, reason)
    # Around this row the tag is clearly not near the tracklet.
    if cfg.away_window_s is not None and cfg.away_factor_offline is not None:
        away = away_rows(t_rows, pc.row_track, row_tag, pc.row_dist,
                         0.5 * float(cfg.away_window_s),
                         float(cfg.away_factor_offline) * params.c_th)
        reason = np.where((reason == _R_OK) & away, _R_AWAY, reason)
    conf = conf_t[pc.row_track]
    if cfg.carrier_hmm is not None:
        row_tag, reason, conf = _apply_carrier_hmm(tracklets, pc, frame_idx, tag_data,
                                                   asg.tag_of, row_tag, reason, conf, bound,
                                                   params.c_th, cfg)
    # Near-equally close to another tag at this moment.
    if cfg.check_moment_ambiguity and K > 1:
        r = np.nonzero(reason == _R_OK)[0]
        if len(r):
            p_rows = pack_states(tracklets.xy_world_m[r], ground_covariances(
                tracklets, cfg.default_ground_var_m2)[r])
            dist = np.column_stack([
                distances_packed(t, pack_states(xy, cov), t_rows[r], p_rows, params.u_th,
                                 cfg.max_interp_gap_s, hold_s=cfg.max_tag_gap_s)
                for (t, xy, cov, _) in tag_data])
            amb = _moment_ambiguous(dist, row_tag[r], cfg.ambiguity_ratio,
                                    cfg.ambiguity_floor)
            reason[r[amb]] = _R_MOMENT
    names = np.asarray(pc.tag_ids + [""], dtype=object)[row_tag]
    return _identities(tracklets, names, conf, reason)


def tracklet_links(tracklets: Tracklets, row_track: np.ndarray, start_s: np.ndarray,
                   end_s: np.ndarray, config: MatchingConfig
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The carrier model's links between tracklets (:func:`~optincam.matching.carrier_hmm.
    link_weights`), from each tracklet's mean ground position over its first and last
    ``0.5`` s, its velocity over its last second (a least-squares slope, at most 3 m/s)
    and those means' covariances.

    Returns:
        ``(j, k, weight)``, or None where ``carrier_hmm.link_window_s`` is 0.
    """
    hmm = config.carrier_hmm or CarrierHmmConfig()
    if float(hmm.link_window_s) <= 0:
        return None
    J = len(start_s)
    sxy, exy, ev = (np.full((J, 2), np.nan) for _ in range(3))
    scov, ecov = np.zeros((J, 2, 2)), np.zeros((J, 2, 2))
    xy = tracklets.xy_world_m
    cov = ground_covariances(tracklets, config.default_ground_var_m2)
    ok = np.isfinite(xy).all(1) & np.isfinite(cov).all(axis=(1, 2))
    r = np.flatnonzero(ok)
    order = r[np.lexsort((tracklets.t_s[r], row_track[r]))]
    col = row_track[order]
    bounds = np.searchsorted(col, np.arange(J + 1))
    for j in range(J):
        rr = order[bounds[j]:bounds[j + 1]]
        if len(rr) == 0:
            continue
        t = tracklets.t_s[rr]
        for sel, out_xy, out_cov in ((t <= t[0] + 0.5, sxy, scov),
                                     (t >= t[-1] - 0.5, exy, ecov)):
            k = rr[sel]
            out_xy[j] = xy[k].mean(axis=0)
            out_cov[j] = cov[k].mean(axis=0) / len(k)
        tail = t >= t[-1] - 1.0
        if tail.sum() >= 3 and t[tail][-1] - t[tail][0] >= 0.4:
            tt = t[tail] - t[tail].mean()
            v = (tt[:, None] * (xy[rr[tail]] - xy[rr[tail]].mean(axis=0))).sum(axis=0) \
                / (tt ** 2).sum()
            speed = float(np.hypot(*v))
            ev[j] = v * min(1.0, 3.0 / speed) if speed > 0 else v
    return link_weights(start_s, end_s, sxy, exy, ev, scov, ecov, hmm)


def tag_posteriors(t_rows: np.ndarray, row_track: np.ndarray, start_s: np.ndarray,
                   end_s: np.ndarray, row_dist: np.ndarray, config: MatchingConfig,
                   links: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                   ) -> np.ndarray:
    """The carrier model's posterior of every tag for every row (offline, both ways).

    Args:
        t_rows: (R,) row times.
        row_track: (R,) the row's tracklet (column).
        start_s, end_s: (J,) each tracklet's first and last time (a tracklet is present
            at every moment of its span, a moment where it coasts saying nothing).
        row_dist: (K, R) moment distances (NaN: not a valid moment).
        config: ``config.carrier_hmm`` the model, ``config.moment_period_s`` its moments.
        links: The model's links between tracklets (:func:`tracklet_links`; None: none).

    Returns:
        (K, R) posteriors (rows between moments: :func:`fill_off_moments`).
    """
    hmm = config.carrier_hmm or CarrierHmmConfig()
    K, R = row_dist.shape
    out = np.zeros((K, R))
    on = np.flatnonzero(moment_frames(t_rows, config.moment_period_s)[0])
    if len(on) == 0:
        return out
    t_step, step = np.unique(t_rows[on], return_inverse=True)
    n_cols = int(row_track.max()) + 1
    key = step.astype(np.int64) * n_cols + row_track[on]
    key, first = np.unique(key, return_index=True)  # one row per tracklet and moment
    on, step = on[first], step[first]  # (a duplicate row: its neighbours' posterior)
    # A tracklet stays present at the moments within its span where it has no row (it
    # coasts): those moments say nothing about it.
    lo = np.searchsorted(t_step, start_s[:n_cols])
    hi = np.searchsorted(t_step, end_s[:n_cols], side="right")
    span = np.maximum(hi - lo, 0)
    all_col = np.repeat(np.arange(n_cols), span)
    all_step = np.arange(int(span.sum())) - np.repeat(np.cumsum(span) - span, span) \
        + np.repeat(lo, span)
    coast = ~np.isin(all_step.astype(np.int64) * n_cols + all_col, key)
    c_step = np.r_[step, all_step[coast]]
    c_col = np.r_[row_track[on], all_col[coast]]
    models = [hmm]
    if hmm.doubt_entry_young_per_s is not None:
        models.append(replace(hmm, entry_young_per_s=float(hmm.doubt_entry_young_per_s)))
    if hmm.doubt_leave_per_s is not None:
        models.append(replace(hmm, leave_per_s=float(hmm.doubt_leave_per_s)))
    for i in range(K):
        lr = np.r_[log_ratios(row_dist[i, on], hmm), np.zeros(int(coast.sum()))]
        post = np.full(R, np.nan)
        post[on] = np.min([carrier_posteriors(c_step, t_step, c_col, start_s, lr, m,
                                               links=links)[:len(on)]
                           for m in models], axis=0)
        out[i] = fill_off_moments(t_rows, row_track, post)
    return out


def _apply_carrier_hmm(tracklets: Tracklets, pc: PairCosts, frame_idx: np.ndarray,
                       tag_data: list, tag_of: np.ndarray, row_tag: np.ndarray,
                       reason: np.ndarray, conf: np.ndarray, bound: float, c_th: float,
                       cfg: MatchingConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The carrier model over the rules' decisions (``MatchingConfig.carrier_hmm``; the
    module docstring lists the conditions)."""
    hmm = cfg.carrier_hmm
    assert hmm is not None
    t_rows = tracklets.t_s
    links = tracklet_links(tracklets, pc.row_track, pc.start_s, pc.end_s, cfg)
    post = tag_posteriors(t_rows, pc.row_track, pc.start_s, pc.end_s, pc.row_dist,
                          cfg, links)  # (K, R)
    sure = post >= float(hmm.reveal_posterior)
    if links is not None and cfg.chain_min_lead_offline is not None:
        # As for the rules' chains: a row sure only through a link needs its tracklet's
        # lead over everyone else present (``chain_min_lead_offline``).
        post0 = tag_posteriors(t_rows, pc.row_track, pc.start_s, pc.end_s, pc.row_dist, cfg)
        by_link = sure & (post0 < float(hmm.reveal_posterior))
        for i in np.flatnonzero(by_link.any(axis=1)):
            fin = np.flatnonzero(np.isfinite(pc.row_dist[i]))
            lead = alternative_lead(frame_idx[fin], pc.row_track[fin], pc.row_dist[i, fin],
                                    len(pc.start_s), cfg.alternative_cap,
                                    cfg.ambiguity_ratio, cfg.ambiguity_floor)
            bad = by_link[i] & (lead[pc.row_track] < float(cfg.chain_min_lead_offline))
            sure[i, bad] = False
            post[i, bad] = post0[i, bad]
    n_sure = sure.sum(axis=0)
    best = np.argmax(post, axis=0)
    row_tag, reason, conf = row_tag.copy(), reason.copy(), conf.copy()
    shown = reason == _R_OK
    # another tag is sure of a row the rules show for one
    other = shown & ((n_sure - sure[np.maximum(row_tag, 0), np.arange(len(t_rows))]) > 0)
    reason[other] = _R_TAGRIVAL
    # Only rows the rules left unjudged or masked for a rival are candidates (a tag away
    # from the track, stale, shared or near another tag stays masked).
    rescue = np.isin(reason, (_R_UNASSIGNED, _R_TRACKRIVAL)) & (n_sure == 1)
    lo, hi = overlap_intervals(pc.start_s, pc.end_s, cfg.overlap_tolerance_s)
    for i, (t, _, cov, measured) in enumerate(tag_data):
        r = np.flatnonzero(rescue & (best == i))
        if len(r) == 0:
            continue
        cols = pc.row_track[r]
        ok = pc.n_common[i, cols] >= cfg.min_common_moments  # no reveal without evidence
        # no overlap with a tracklet the assignment gave the tag (Eq. 4 with the
        # tolerance: the two cannot both be the carrier, and the program chose the other)
        b = np.flatnonzero(tag_of == i)
        if len(b):
            cand, inv = np.unique(cols, return_inverse=True)
            clash = ((lo[cand, None] <= hi[None, b]) & (lo[None, b] <= hi[cand, None])
                     & (cand[:, None] != b[None, :])).any(axis=1)
            ok &= ~clash[inv]
        ok &= _recent(_valid_reading_times(t, cov, measured, bound), t_rows[r],
                      cfg.max_tag_gap_s)
        # not away from the tag, over all the tracklet's moments with it
        if cfg.away_window_s is not None and cfg.away_factor_offline is not None:
            tag_r = np.where(np.isin(pc.row_track, cols), i, -1)
            ok &= ~away_rows(t_rows, pc.row_track, tag_r, pc.row_dist,
                             0.5 * float(cfg.away_window_s),
                             float(cfg.away_factor_offline) * c_th)[r]
        rescue[r[~ok]] = False
    r = np.flatnonzero(rescue)
    before = reason.copy()
    row_tag[r] = best[r]
    reason[r] = _R_OK
    conf[r] = post[best[r], r]
    # Never two boxes of one tag in a frame: a revealed row beside the rules' own row of
    # that tag stays masked as it was; two of the model's are both masked (tag_shared).
    shown = np.flatnonzero(reason == _R_OK)
    if len(shown):
        key = frame_idx[shown].astype(np.int64) * len(pc.tag_ids) + row_tag[shown]
        _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
        by_model = rescue[shown]
        with_rules = np.bincount(inv, weights=~by_model, minlength=len(counts)) > 0
        clash = by_model & (counts[inv] > 1)
        back = shown[clash & with_rules[inv]]
        both = shown[clash & ~with_rules[inv]]
        reason[back] = before[back]
        reason[both] = _R_SHARED
        row_tag[back] = row_tag[both] = -1
    return row_tag, reason, conf


# ---------------------------------------------------------------------------- online


class _Columns:
    """Named column arrays with amortised append and cheap dropping from the front."""

    def __init__(self, spec: dict[str, tuple[type | str, tuple[int, ...]]]) -> None:
        self._spec = spec
        self._data = {k: np.empty((64, *shape), dtype) for k, (dtype, shape) in spec.items()}
        self.head = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size - self.head

    def __getitem__(self, name: str) -> np.ndarray:
        return self._data[name][self.head:self.size]

    def append(self, **cols: np.ndarray) -> None:
        n = len(next(iter(cols.values())))
        if n == 0:
            return
        cap = len(next(iter(self._data.values())))
        if self.size + n > cap:
            live = self.size - self.head
            new_cap = max(64, 2 * (live + n)) if live + n > cap // 2 else cap
            for k, arr in self._data.items():
                fresh = np.empty((new_cap, *arr.shape[1:]), arr.dtype)
                fresh[:live] = arr[self.head:self.size]
                self._data[k] = fresh
            self.head, self.size = 0, live
        for k, v in cols.items():
            self._data[k][self.size:self.size + n] = v
        self.size += n

    def drop(self, n: int) -> None:
        self.head = min(self.head + int(n), self.size)


class _TagState:
    """One tag in the online matcher: its readings, and its moments in the window."""

    def __init__(self) -> None:
        self.readings = _Columns({"t": (np.float64, ()), "p": (np.float64, (8,))})
        self.valid_t = _Columns({"t": (np.float64, ())})
        self.alive_t = _Columns({"t": (np.float64, ())})  # measured, any covariance
        self.moments = _Columns({"t": (np.float64, ()), "slot": (np.int64, ()),
                                 "d": (np.float64, ()), "p": (np.float64, (8,))})
        self.ptr = 0  # global tracklet-row index up to which this tag's moments are made
        self.refined = _Columns({"t": (np.float64, ()), "p": (np.float64, (8,))})
        self.up = 0  # live moments before this index are final (refined or past hope)

    @property
    def last_t(self) -> float:
        t = self.readings["t"]
        return float(t[-1]) if len(t) else -math.inf


class OnlineMatcher:
    """Causal, incremental matching on a sliding window.

    Feed data as it arrives with :meth:`update` (rows with ``t_s <= now_s`` only, in time
    order per tag and for tracklets) and ask for a frame's decisions with :meth:`decide`;
    a decision uses only what was fed so far, and is returned, never revised.

    The window: at ``now_s`` the costs are the means of the moments with
    ``now_s - window_s <= t <= now_s``. A moment (tracklet row on the moment grid x tag)
    is made once, when the tag's next output after the row's time has arrived
    (interpolation, as offline), or as invalid once no future output can bracket it
    (``now_s - max_interp_gap_s``
    passed the row without one). Per pair the matcher keeps running sums of the moments'
    distances and counts, adding moments as they are made and subtracting them as they
    leave the window, so an update costs work proportional to the new data. The program
    is re-solved whenever these sums changed, over the tracklets admissible in the window
    only (at least ``min_common_moments`` moments in the window for some tag and a cost
    <= ``c_th``), with each tracklet's observed span so far as its interval. The privacy
    rules of the module docstring apply with the window's costs and moments, and with
    the tag readings fed so far.

    Args:
        params: The calibrated thresholds; None masks everyone.
        config: Settings (``online_window_s`` is the default window).
        window_s: Window length, seconds (default ``config.online_window_s``).
        tag_lag_s: How long after its time a tag row arrives (fixed-lag smoothed states):
            a tracklet row waits that much longer for the tag row that brackets it.
        refine_lag_s: None, or the lag of a second stream of tag states (fed as
            ``refined_rows``, each known that long after its time; longer than
            ``tag_lag_s``): every moment is first made with the states known at once and
            its distance replaced by the refined state's once that arrives (the causal
            decision at a frame then uses better states for the tracklet's older
            moments). A moment the refined stream cannot bracket keeps its first value.
    """

    def __init__(self, params: MatchingParams | None,
                 config: MatchingConfig = MatchingConfig(), window_s: float | None = None,
                 tag_lag_s: float = 0.0, refine_lag_s: float | None = None) -> None:
        self.params = params
        self.config = config
        self.tag_lag_s = float(tag_lag_s)
        if not self.tag_lag_s >= 0:
            raise ValueError("tag_lag_s must be >= 0")
        self.refine_lag_s = None if refine_lag_s is None else float(refine_lag_s)
        if self.refine_lag_s is not None and not (math.isfinite(self.refine_lag_s)
                                                  and self.refine_lag_s >= self.tag_lag_s):
            raise ValueError("refine_lag_s must be finite and >= tag_lag_s")
        self.window_s = float(config.online_window_s if window_s is None else window_s)
        if not (self.window_s > 0):
            raise ValueError("window_s must be positive")
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget everything fed so far."""
        self.now_s = -math.inf
        self._tag_index: dict[str, int] = {}
        self._tags: list[_TagState] = []
        self._slot_of: dict[int, int] = {}
        self._slot_track = np.zeros(64, np.int64)
        self._first = np.zeros(64)
        self._last = np.zeros(64)
        self._first_xy = np.full((64, 2), np.nan)
        self._last_xy = np.full((64, 2), np.nan)
        self._n_slots = 0
        self._S = np.zeros((0, 64))
        self._N = np.zeros((0, 64), np.int64)
        self._rows = _Columns({"t": (np.float64, ()), "slot": (np.int64, ()),
                               "p": (np.float64, (8,))})
        self._row_base = 0
        self._last_row_t = -math.inf
        self._hist: dict[int, tuple[list[float], list[float], list[float]]] = {}
        self._dirty = False
        self._tag_of = np.full(64, -1, np.int64)
        self._conf = np.zeros(64)
        self._tag_rival = np.zeros(64, bool)
        self._rivals: dict[int, np.ndarray] = {}
        self._lead = np.full(64, -math.inf)  # assigned slots: alternative_lead
        self._contact_t = np.full(64, -math.inf)  # last contact of each slot's box
        self._seen_t = np.full(64, -math.inf)     # last decided frame with the slot
        self._reacq_t = np.full(64, -math.inf)    # last re-acquisition after a gap
        self._rival_t = np.full(64, -math.inf)    # last frame a rival counted (not held)
        self._last_valid = np.full((0, 64), -math.inf)  # (K, slots) last valid moment
        self._last_frame_t = -math.inf
        self._frame_dt = math.inf
        self._moment_t = -math.inf  # last frame of the moment grid
        self.stats = {"updates": 0, "solves": 0, "solve_ms": 0.0, "update_ms": 0.0}

    @property
    def tag_ids(self) -> list[str]:
        """The tags seen so far, in index order."""
        return list(self._tag_index)

    def _grow_slots(self, need: int) -> None:
        cap = len(self._first)
        if need <= cap:
            return
        new = max(need, 2 * cap)
        for name, fill in (("_slot_track", 0), ("_first", 0.0), ("_last", 0.0),
                           ("_tag_of", -1), ("_conf", 0.0), ("_tag_rival", False),
                           ("_contact_t", -math.inf), ("_seen_t", -math.inf),
                           ("_reacq_t", -math.inf), ("_rival_t", -math.inf),
                           ("_lead", -math.inf)):
            old = getattr(self, name)
            arr = np.full(new, fill, old.dtype)
            arr[:cap] = old
            setattr(self, name, arr)
        for name in ("_first_xy", "_last_xy"):
            old = getattr(self, name)
            arr = np.full((new, 2), np.nan)
            arr[:cap] = old
            setattr(self, name, arr)
        for name, fill in (("_S", 0), ("_N", 0), ("_last_valid", -math.inf)):
            old = getattr(self, name)
            arr = np.full((old.shape[0], new), fill, old.dtype)
            arr[:, :cap] = old
            setattr(self, name, arr)

    def _tag(self, tag_id: str) -> int:
        i = self._tag_index.get(tag_id)
        if i is None:
            i = len(self._tags)
            self._tag_index[tag_id] = i
            st = _TagState()
            st.ptr = self._row_base + len(self._rows)
            self._tags.append(st)
            self._S = np.vstack([self._S, np.zeros((1, self._S.shape[1]))])
            self._N = np.vstack([self._N, np.zeros((1, self._N.shape[1]), np.int64)])
            self._last_valid = np.vstack([self._last_valid,
                                          np.full((1, self._last_valid.shape[1]), -math.inf)])
        return i

    def _slots(self, track_ids: np.ndarray, t: np.ndarray) -> np.ndarray:
        out = np.empty(len(track_ids), np.int64)
        for k, tid in enumerate(track_ids.tolist()):
            s = self._slot_of.get(tid)
            if s is None:
                s = self._n_slots
                self._grow_slots(s + 1)
                self._slot_of[tid] = s
                self._slot_track[s] = tid
                self._first[s] = t[k]
                self._n_slots += 1
            out[k] = s
        np.maximum.at(self._last, out, t)
        return out

    # ------------------------------------------------------------------ feeding
    def update(self, now_s: float, tag_rows: TagTracks | None = None,
               tracklet_rows: Tracklets | None = None,
               refined_rows: TagTracks | None = None) -> None:
        """Feed the rows that arrived by ``now_s`` and bring the matching up to date.

        Args:
            now_s: The current time (camera clock); never decreases.
            tag_rows: New tag-track rows, all with ``t_s <= now_s`` and not before the
                tag's previous row.
            tracklet_rows: New tracklet rows, all with ``t_s <= now_s`` and not before the
                previous tracklet rows.
            refined_rows: With ``refine_lag_s``: new rows of the refined stream, their
                states in ``xyz_world_m`` / ``cov_xy_m2``, each fed at or after its time
                plus ``refine_lag_s``.

        Raises:
            ValueError: Time runs backwards or a row lies in the future.
        """
        tags = None
        if tag_rows is not None and len(tag_rows):
            xy = tag_rows.xyz_world_m[:, :2]
            tags = (tag_rows.t_s, tag_rows.tag_id, xy, tag_rows.cov_xy_m2,
                    used_mask(tag_rows))
        rows = None
        if tracklet_rows is not None and len(tracklet_rows):
            rows = (tracklet_rows.t_s, tracklet_rows.track_id, tracklet_rows.xy_world_m,
                    ground_covariances(tracklet_rows, self.config.default_ground_var_m2))
        refined = None
        if refined_rows is not None and len(refined_rows):
            refined = (refined_rows.t_s, refined_rows.tag_id,
                       refined_rows.xyz_world_m[:, :2], refined_rows.cov_xy_m2)
        self._update(float(now_s), tags, rows, refined)

    def _update(self, now: float, tags: tuple | None, rows: tuple | None,
                refined: tuple | None = None) -> None:
        t0 = time.perf_counter()
        if now < self.now_s:
            raise ValueError(f"time runs backwards: {now} after {self.now_s}")
        self.now_s = now
        if tags is not None:
            self._ingest_tags(now, *tags)
        if refined is not None:
            self._ingest_refined(now, *refined)
        if rows is not None:
            self._ingest_rows(now, *rows)
        self._advance(now)
        if self._dirty and self.params is not None:
            self._solve()
        self.stats["updates"] += 1
        self.stats["update_ms"] += 1e3 * (time.perf_counter() - t0)

    def _tag_batches(self, t: np.ndarray, tag_id: np.ndarray, xy: np.ndarray, cov: np.ndarray,
                     stream: str) -> Iterator[tuple[_TagState, np.ndarray]]:
        """Per tag (created on first sight), its usable new rows in time order, checked
        not to go back before the tag's ``stream`` buffer (``readings`` or ``refined``)."""
        good = np.isfinite(t) & np.isfinite(xy).all(1) & np.isfinite(cov).all(axis=(1, 2))
        for tid in dict.fromkeys(tag_id.tolist()):
            sel = np.nonzero((tag_id == tid) & good)[0]
            st = self._tags[self._tag(str(tid))]
            if len(sel) == 0:
                continue
            sel = sel[np.argsort(t[sel], kind="stable")]
            buf = getattr(st, stream)
            if len(buf) and t[sel[0]] < buf["t"][-1]:
                what = "refined rows" if stream == "refined" else "rows"
                raise ValueError(f"tag {tid!r}: {what} out of time order")
            yield st, sel

    def _stream_rows(self, buf: _Columns, t: np.ndarray, xy: np.ndarray, cov: np.ndarray,
                     sd: float | None) -> None:
        """Append new rows of one tag stream with their causal velocities."""
        buf.append(t=t, p=self._with_velocity(pack_states(xy, cov),
                                              self._stream_velocities(buf, t, xy, sd), sd))

    def _ingest_tags(self, now: float, t: np.ndarray, tag_id: np.ndarray, xy: np.ndarray,
                     cov: np.ndarray, measured: np.ndarray) -> None:
        if (t > now).any():
            raise ValueError("tag rows after now_s fed to the online matcher")
        bound = (_stale_bound(self.params.u_th, self.config) if self.params is not None
                 else -math.inf)
        for st, sel in self._tag_batches(t, tag_id, xy, cov, "readings"):
            self._stream_rows(st.readings, t[sel], xy[sel], cov[sel], self._velocity_sd)
            ok = measured[sel] & (max_eig_2x2(cov[sel]) <= bound)
            st.valid_t.append(t=t[sel][ok])
            st.alive_t.append(t=t[sel][measured[sel]])

    def _ingest_refined(self, now: float, t: np.ndarray, tag_id: np.ndarray, xy: np.ndarray,
                        cov: np.ndarray) -> None:
        if self.refine_lag_s is None:
            raise ValueError("refined tag rows fed to an online matcher without refine_lag_s")
        if (t + self.refine_lag_s > now + 1e-9).any():
            raise ValueError("refined tag rows fed before their lag passed")
        for st, sel in self._tag_batches(t, tag_id, xy, cov, "refined"):
            self._stream_rows(st.refined, t[sel], xy[sel], cov[sel], self._refined_velocity_sd)

    def _ingest_rows(self, now: float, t: np.ndarray, track_id: np.ndarray, xy: np.ndarray,
                     cov: np.ndarray) -> None:
        if (t > now).any():
            raise ValueError("tracklet rows after now_s fed to the online matcher")
        order = np.argsort(t, kind="stable")
        t, track_id, xy, cov = t[order], track_id[order], xy[order], cov[order]
        if t[0] < self._last_row_t:
            raise ValueError("tracklet rows out of time order")
        self._last_row_t = float(t[-1])
        slots = self._slots(track_id, t)
        fin = np.flatnonzero(np.isfinite(xy).all(1))
        if len(fin):
            self._last_xy[slots[fin]] = xy[fin]  # rows in time order: the last one stays
            rev = fin[::-1]
            unset = ~np.isfinite(self._first_xy[slots[rev], 0])
            self._first_xy[slots[rev[unset]]] = xy[rev[unset]]  # the first one stays
        p = self._with_velocity(pack_states(xy, cov), self._row_velocities(t, slots, xy),
                                self._row_velocity_sd)
        moment, self._moment_t = moment_frames(t, self.config.moment_period_s,
                                               self._moment_t)
        p[~moment] = np.nan  # off the moment grid: never a moment
        self._rows.append(t=t, slot=slots, p=p)

    def _stream_velocity_sd(self, lag_s: float | None) -> float | None:
        cfg = self.config
        if lag_s is None:
            return None
        on = cfg.online_velocity
        if on == "auto":
            on = lag_s >= cfg.velocity_half_s
        return cfg.velocity_sd_mps if on else None

    @property
    def _velocity_sd(self) -> float | None:
        """Velocity term of the first tag stream (``online_velocity``)."""
        return self._stream_velocity_sd(self.tag_lag_s)

    @property
    def _refined_velocity_sd(self) -> float | None:
        """Velocity term of the refined tag stream."""
        return self._stream_velocity_sd(self.refine_lag_s)

    @property
    def _row_velocity_sd(self) -> float | None:
        """Rows carry velocities when either tag stream uses them."""
        sd = self._velocity_sd
        return sd if sd is not None else self._refined_velocity_sd

    @staticmethod
    def _with_velocity(packed: np.ndarray, v: np.ndarray, sd: float | None) -> np.ndarray:
        """:func:`~optincam.matching.costs.with_velocity`, the variance NaN (no velocity
        term) without ``sd``."""
        return with_velocity(packed, v, 0.5 * float(sd) ** 2 if sd is not None else np.nan)

    def _row_velocities(self, t: np.ndarray, slots: np.ndarray, xy: np.ndarray
                        ) -> np.ndarray:
        """Causal velocities of new rows (time-sorted): each row's ground position less
        its tracklet's position ``2 velocity_half_s`` earlier (interpolated between that
        tracklet's earlier rows), over that time; NaN without such history."""
        out = np.full((len(t), 2), np.nan)
        if self._row_velocity_sd is None:
            return out
        span = 2.0 * self.config.velocity_half_s
        for k in np.flatnonzero(np.isfinite(xy).all(1)).tolist():
            h = self._hist.setdefault(int(slots[k]), ([], [], []))
            ht, hx, hy = h
            tk = float(t[k])
            t0 = tk - span
            if ht and ht[0] <= t0 and not spans_gap(
                    np.array([*ht, tk]), np.array([t0]), np.array([tk]),
                    self.config.max_interp_gap_s)[0]:
                out[k, 0] = (xy[k, 0] - np.interp(t0, ht, hx)) / span
                out[k, 1] = (xy[k, 1] - np.interp(t0, ht, hy)) / span
            ht.append(tk)
            hx.append(float(xy[k, 0]))
            hy.append(float(xy[k, 1]))
            while len(ht) > 2 and ht[1] <= t0:  # keep one sample at or before t0
                del ht[0], hx[0], hy[0]
        return out

    def _stream_velocities(self, old: _Columns, t: np.ndarray, xy: np.ndarray,
                           sd: float | None) -> np.ndarray:
        """Causal velocities of a tag stream's new rows after the buffered ``old`` ones
        (as :meth:`_row_velocities`); NaN when the stream has no velocity term."""
        if sd is None or len(t) == 0:
            return np.full((len(t), 2), np.nan)
        cfg = self.config
        # the buffered rows from the last one at or before the earliest window start
        ot = old["t"]
        k = max(int(np.searchsorted(ot, t[0] - 2.0 * cfg.velocity_half_s, side="right")) - 1,
                0)
        all_t = np.concatenate([ot[k:], t])
        all_xy = np.vstack([old["p"][k:, :2], xy])
        v = finite_difference_velocity(all_t, all_xy, np.zeros(len(all_t), np.int64),
                                       cfg.velocity_half_s, causal=True,
                                       max_gap_s=cfg.max_interp_gap_s)
        return v[len(all_t) - len(t):]

    def _advance(self, now: float) -> None:
        """Make the moments that became decidable, and drop those that left the window."""
        cfg = self.config
        u_th = self.params.u_th if self.params is not None else -math.inf
        row_t = self._rows["t"]
        base = self._row_base
        end = base + len(row_t)
        w0 = now - self.window_s
        keep_readings = (now - self.window_s - cfg.max_interp_gap_s - cfg.max_tag_gap_s
                         - self.tag_lag_s)
        for i, st in enumerate(self._tags):
            if st.ptr < end:
                bound = max(st.last_t, now - cfg.max_interp_gap_s - self.tag_lag_s)
                lo = st.ptr - base
                hi = lo + int(np.searchsorted(row_t[lo:], bound, side="right"))
                if hi > lo:
                    rd = st.readings
                    rp = self._rows["p"][lo:hi]
                    d = distances_packed(rd["t"], rd["p"], row_t[lo:hi], rp, u_th,
                                         cfg.max_interp_gap_s)
                    ok = np.isfinite(d)
                    # With a refined stream, moments of positioned rows are kept even if
                    # invalid now: the refined state may make them valid.
                    keep = (ok | np.isfinite(rp[:, 0])) if self.refine_lag_s is not None \
                        else ok
                    if keep.any():
                        slots = self._rows["slot"][lo:hi]
                        st.moments.append(t=row_t[lo:hi][keep], slot=slots[keep], d=d[keep],
                                          p=rp[keep])
                        np.add.at(self._S[i], slots[ok], d[ok])
                        np.add.at(self._N[i], slots[ok], 1)
                        np.maximum.at(self._last_valid[i], slots[ok], row_t[lo:hi][ok])
                        self._dirty = True
                    st.ptr = base + hi
            if self.refine_lag_s is not None:
                self._refine(i, st, now, u_th)
            # Evict moments that left the window.
            mt = st.moments["t"]
            n_old = int(np.searchsorted(mt, w0, side="left"))
            if n_old:
                d_old = st.moments["d"][:n_old]
                fin = np.isfinite(d_old)
                slots = st.moments["slot"][:n_old][fin]
                np.subtract.at(self._S[i], slots, d_old[fin])
                np.subtract.at(self._N[i], slots, 1)
                zero = slots[self._N[i, slots] == 0]
                self._S[i, zero] = 0.0
                st.moments.drop(n_old)
                st.up = max(st.up - n_old, 0)
                self._dirty = True
            # Old readings are needed neither for moments nor for the privacy rules.
            rt = st.readings["t"]
            n_old = min(int(np.searchsorted(rt, keep_readings, side="left")), len(rt) - 2)
            if n_old > 0:
                st.readings.drop(n_old)
            for buf in (st.valid_t, st.alive_t):
                vt = buf["t"]
                n_old = min(int(np.searchsorted(vt, keep_readings, side="left")),
                            len(vt) - 1)
                if n_old > 0:
                    buf.drop(n_old)
            ft = st.refined["t"]
            if len(ft):
                first = st.moments["t"][st.up] if st.up < len(st.moments) else now
                keep_from = first - cfg.max_interp_gap_s - 2.0 * cfg.velocity_half_s
                n_old = min(int(np.searchsorted(ft, keep_from, side="left")), len(ft) - 2)
                if n_old > 0:
                    st.refined.drop(n_old)
        if self._tags:
            done = min(st.ptr for st in self._tags) - base
        else:  # a tag created later starts at the end of the buffer (see _tag)
            done = len(row_t)
        if done > 0:
            self._rows.drop(done)
            self._row_base += done

    def _refine(self, i: int, st: _TagState, now: float, u_th: float) -> None:
        """Replace the distances of tag ``i``'s moments that the refined stream now
        brackets; moments it can no longer bracket become final as they are."""
        assert self.refine_lag_s is not None
        cfg = self.config
        ft = st.refined["t"]
        bound = max(float(ft[-1]) if len(ft) else -math.inf,
                    now - self.refine_lag_s - cfg.max_interp_gap_s)
        mt = st.moments["t"]
        lo = st.up
        hi = lo + int(np.searchsorted(mt[lo:], bound, side="right"))
        if hi <= lo:
            return
        d_old = st.moments["d"][lo:hi]
        d_new = distances_packed(ft, st.refined["p"], mt[lo:hi], st.moments["p"][lo:hi],
                                 u_th, cfg.max_interp_gap_s)
        d_fin = np.where(np.isfinite(d_new), d_new, d_old)
        slots = st.moments["slot"][lo:hi]
        was, now_ok = np.isfinite(d_old), np.isfinite(d_fin)
        changed = now_ok & (~was | (d_fin != d_old))
        if changed.any():
            np.subtract.at(self._S[i], slots[was & changed], d_old[was & changed])
            np.subtract.at(self._N[i], slots[was & changed], 1)
            np.add.at(self._S[i], slots[changed], d_fin[changed])
            np.add.at(self._N[i], slots[changed], 1)
            np.maximum.at(self._last_valid[i], slots[changed], mt[lo:hi][changed])
            st.moments["d"][lo:hi] = d_fin
            self._dirty = True
        st.up = hi

    # ------------------------------------------------------------------ solving
    def _solve(self) -> None:
        t0 = time.perf_counter()
        cfg, params = self.config, self.params
        assert params is not None
        self._dirty = False
        K, n = len(self._tags), self._n_slots
        self._tag_of[:n] = -1
        self._conf[:n] = 0.0
        self._tag_rival[:n] = False
        self._rivals = {}
        self._lead[:n] = -math.inf
        if K == 0 or n == 0:
            return
        N = self._N[:, :n]
        with np.errstate(divide="ignore", invalid="ignore"):
            cost = np.where(N > 0, self._S[:, :n] / np.maximum(N, 1), np.inf)
        admissible = (N >= cfg.min_common_moments) & (cost <= params.c_th)
        cand = np.nonzero(admissible.any(axis=0))[0]
        if len(cand) == 0:
            return
        gated = np.where(admissible[:, cand], cost[:, cand], np.inf)
        window = [self._window_moments(st) for st in self._tags]
        admitted = lead_admitted(window, gated, n, cand, cfg)
        leads = partial(pair_leads, window, n, cand, cfg)
        asg = solve_assignment(gated, *overlap_intervals(self._first[cand], self._last[cand],
                                                         cfg.overlap_tolerance_s),
                               params.c_th,
                               eps=cfg.objective_eps, formulation=cfg.formulation,  # type: ignore[arg-type]
                               method=cfg.solver,  # type: ignore[arg-type]
                               weights=pair_weights(cost[:, cand], N[:, cand], params.c_th,
                                                    cfg, self._first[cand],
                                                    self._last[cand], self._first_xy[cand],
                                                    self._last_xy[cand], admitted=admitted,
                                                    lead=leads, min_lead=cfg.chain_min_lead))
        self._tag_of[cand] = asg.tag_of
        conf, rival = _judge_tracklets(cost[:, cand], N[:, cand], asg.tag_of, params.c_th, cfg)
        self._conf[cand] = conf
        self._tag_rival[cand] = rival
        if cfg.check_tracklet_rivals:
            for i, wm in enumerate(window):
                a = cand[asg.tag_of == i]
                if len(a) == 0 or wm is None:
                    continue
                fidx, ms, md = wm
                used = np.zeros(n, bool)
                used[ms] = True
                used[a] = True
                us = np.nonzero(used)[0]
                col = np.cumsum(used) - 1
                riv = _rival_matrix(fidx, col[ms], md, int(fidx[-1]) + 1, len(us),
                                    col[a], cfg.rival_min_common, cfg.ambiguity_ratio,
                                    cfg.ambiguity_floor, cfg.rival_margin)
                if cfg.rival_cost_factor is not None:
                    riv &= ~(cost[i, us] > cfg.rival_cost_factor * params.c_th)[None, :]
                if cfg.alternative_margin is not None:
                    lead = alternative_lead(fidx, col[ms], md, len(us), cfg.alternative_cap,
                                            cfg.ambiguity_ratio, cfg.ambiguity_floor)
                    self._lead[a] = lead[col[a]]
                    riv[lead[col[a]] >= cfg.alternative_margin] = False
                for k in np.nonzero(riv.any(axis=1))[0]:
                    self._rivals[int(a[k])] = us[riv[k]]
        self.stats["solves"] += 1
        self.stats["solve_ms"] += 1e3 * (time.perf_counter() - t0)

    @staticmethod
    def _window_moments(st: _TagState) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The tag's valid moments in the window as ``(frame index, slot, distance)``
        (None: none). Moments are in time order: frame index by counting time steps."""
        md = st.moments["d"]
        fin = np.isfinite(md)
        if not fin.any():
            return None
        mt = st.moments["t"][fin]
        fidx = np.concatenate([[0], np.cumsum(np.diff(mt) > 0)])
        return fidx, st.moments["slot"][fin], md[fin]

    # ------------------------------------------------------------------ deciding
    def decide(self, rows: Tracklets) -> Identities:
        """Decisions for the rows of one frame, from what was fed so far.

        Args:
            rows: All tracklet rows of one frame (already fed with :meth:`update`; the
                frame is at most ``window_s`` old).

        Returns:
            Their identity rows (with ``mask_reason``).
        """
        if len(rows) == 0:
            return _all_masked(rows, _R_UNASSIGNED)
        names, conf, reason = self._decide(
            float(rows.t_s[0]), rows.track_id, rows.xy_world_m,
            ground_covariances(rows, self.config.default_ground_var_m2), rows.xyxy,
            rows.head_xyxy)
        return _identities(rows, names, conf, reason)

    def _away(self, slot: int, tag: int, t_f: float) -> bool:
        """The tracklet's moments with the tag over the last ``away_window_s`` (up to the
        frame) have a mean distance above ``away_factor * c_th``: right now the tag is
        not near this person (the track may have switched to someone else)."""
        cfg, st = self.config, self._tags[tag]
        assert cfg.away_window_s is not None and self.params is not None
        mt = st.moments["t"]
        lo = int(np.searchsorted(mt, t_f - cfg.away_window_s, side="left"))
        hi = int(np.searchsorted(mt, t_f, side="right"))
        if hi <= lo:
            return False
        mine = st.moments["slot"][lo:hi] == slot
        d = st.moments["d"][lo:hi][mine]
        d = d[np.isfinite(d)]
        return bool(len(d) and d.mean() > cfg.away_factor * self.params.c_th)

    def _rival_active(self, slot: int, present: np.ndarray, t_f: float, tag: int) -> bool:
        """Whether a tracklet (``slot``, assigned to tag index ``tag``) has a rival that
        counts at frame time ``t_f``, with the slots ``present`` in the frame: one of its
        rivals (:meth:`_solve`) is present; or, with ``rival_persists``, one of them is
        within its span so far or ``chain_gap_s`` after it, or a present tracklet too
        young to compare (fewer than ``rival_min_common`` moments with the tag, at least
        one) is so far about as close to the tag."""
        cfg = self.config
        if cfg.alternative_margin is not None and self._lead[slot] >= cfg.alternative_margin:
            return False  # no one else can explain the tag over its span
        riv = self._rivals.get(slot)
        if riv is not None:
            if np.isin(riv, present).any():
                return True
            if cfg.rival_persists and ((self._first[riv] <= t_f)
                                       & (t_f <= self._last[riv] + cfg.chain_gap_s)).any():
                return True
        if not cfg.rival_persists:
            return False
        n = self._N[tag, present]
        young = present[(n >= 1) & (n < cfg.rival_min_common) & (present != slot)]
        if len(young) == 0:
            return False
        own = self._S[tag, slot] / max(int(self._N[tag, slot]), 1)
        theirs = self._S[tag, young] / self._N[tag, young]
        return bool((theirs < cfg.ambiguity_ratio * max(own, cfg.ambiguity_floor)).any())

    def _note_contacts(self, t_f: float, slots: np.ndarray, xyxy: np.ndarray | None,
                       head_xyxy: np.ndarray | None) -> None:
        """Record, for the known slots of a frame, whether another row's head is near
        theirs (``contact_head_sizes``) or their track missed the previous frame (it may
        have been picked up again on someone else): a contact. Without boxes every row
        is in contact."""
        if t_f > self._last_frame_t:
            self._frame_dt = min(self._frame_dt, t_f - self._last_frame_t)
        known = slots >= 0
        if not known.any():
            self._last_frame_t = t_f
            return
        ks = slots[known]
        # Missed the previous frame, or a frame no row came from (more than 1.5 of the
        # shortest frame interval seen since the last row).
        seen = self._seen_t[ks]
        gap = (seen < self._last_frame_t - 1e-9) | (t_f - seen > 1.5 * self._frame_dt)
        if xyxy is None:
            touch = np.ones(len(slots), bool)
        else:
            centre, size = head_points(np.asarray(xyxy, float), head_xyxy)
            d = np.linalg.norm(centre[:, None] - centre[None], axis=2)
            near = d < self.config.contact_head_sizes * np.maximum(size[:, None], size[None])
            np.fill_diagonal(near, False)
            touch = near.any(axis=1) | ~np.isfinite(centre).all(1)
        hit = touch[known] | gap
        self._contact_t[ks[hit]] = t_f
        if self.config.reacquire_gap_s is not None:
            # unseen longer than the gap (and than 1.5 frame intervals: slow streams)
            gap_s = max(float(self.config.reacquire_gap_s), 1.5 * self._frame_dt)
            lost = np.isfinite(seen) & (t_f - seen > gap_s + 1e-9)
            self._reacq_t[ks[lost]] = t_f
        self._seen_t[ks] = t_f
        self._last_frame_t = t_f

    def _isolated(self, slot: int, tag: int, t_f: float) -> bool:
        """The slot's row may stay revealed although its tag is too uncertain to check it
        (``isolated_unverified_s``): the tag is still read, the last valid moment is recent
        and no contact came after it."""
        cfg = self.config
        if cfg.isolated_unverified_s is None:
            return False
        lv = self._last_valid[tag, slot]
        return bool(t_f - lv <= cfg.isolated_unverified_s and self._contact_t[slot] < lv
                    and _recent(self._tags[tag].alive_t["t"], np.full(1, t_f),
                                cfg.max_tag_gap_s)[0])

    def _decide(self, t_f: float, track_id: np.ndarray, xy: np.ndarray, cov: np.ndarray,
                xyxy: np.ndarray | None = None, head_xyxy: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = len(track_id)
        cfg, params = self.config, self.params
        names_all = np.asarray(self.tag_ids + [""], dtype=object)
        slots = np.array([self._slot_of.get(int(k), -1) for k in track_id.tolist()], np.int64)
        self._note_contacts(t_f, slots, xyxy, head_xyxy)
        if params is None:
            return np.full(m, "", object), np.zeros(m), np.full(m, _R_NOCAL)
        known = slots >= 0
        row_tag = np.where(known, self._tag_of[np.maximum(slots, 0)], -1)
        conf = np.where(row_tag >= 0, self._conf[np.maximum(slots, 0)], 0.0)
        reason = np.where(row_tag >= 0, _R_OK, _R_UNASSIGNED)
        tq = np.full(1, t_f)
        for i in np.unique(row_tag[row_tag >= 0]):
            if not _recent(self._tags[i].valid_t["t"], tq, cfg.max_tag_gap_s)[0]:
                for r in np.nonzero((row_tag == i) & (reason == _R_OK))[0]:
                    if not self._isolated(int(slots[r]), int(i), t_f):
                        reason[r] = _R_STALE
        ok = reason == _R_OK
        reason[ok & self._tag_rival[np.maximum(slots, 0)]] = _R_TAGRIVAL
        if cfg.overlap_tolerance_s > 0:
            n = self._n_slots
            pad = float(cfg.rival_span_s or 0.0)
            alive = (self._first[:n] - pad <= t_f) & (self._last[:n] + pad >= t_f)
            for r in np.nonzero(reason == _R_OK)[0]:
                other = alive & (self._tag_of[:n] == row_tag[r])
                other[slots[r]] = False
                if other.any():
                    reason[r] = _R_SHARED
        if cfg.check_tracklet_rivals:
            present = slots[known]
            for r in np.nonzero(reason == _R_OK)[0]:
                if self._rival_active(int(slots[r]), present, t_f, int(row_tag[r])):
                    reason[r] = _R_TRACKRIVAL
            if cfg.rival_hold_s is not None:
                sl = slots[reason == _R_TRACKRIVAL]
                self._rival_t[sl] = np.maximum(self._rival_t[sl], t_f)
                r = np.nonzero(reason == _R_OK)[0]
                held = t_f - self._rival_t[slots[r]] < float(cfg.rival_hold_s)
                reason[r[held]] = _R_TRACKRIVAL
        if cfg.away_window_s is not None:
            for r in np.nonzero(reason == _R_OK)[0]:
                sl, ti = int(slots[r]), int(row_tag[r])
                reacq = self._reacq_t[sl]
                if (t_f - reacq < cfg.away_window_s or self._last_valid[ti, sl] < reacq
                        or self._away(sl, ti, t_f)):
                    reason[r] = _R_AWAY
        K = len(self._tags)
        r = np.nonzero(reason == _R_OK)[0]
        if cfg.check_moment_ambiguity and K > 1 and len(r):
            p_rows = pack_states(xy[r], cov[r])
            tq = np.full(len(r), t_f)
            dist = np.column_stack([
                distances_packed(st.readings["t"], st.readings["p"], tq, p_rows, params.u_th,
                                 cfg.max_interp_gap_s, hold_s=cfg.max_tag_gap_s)
                for st in self._tags])
            amb = _moment_ambiguous(dist, row_tag[r], cfg.ambiguity_ratio,
                                    cfg.ambiguity_floor)
            reason[r[amb]] = _R_MOMENT
        return names_all[row_tag], conf, reason


def online_tag_lag(tag_tracks: TagTracks, config: MatchingConfig) -> tuple[float, bool]:
    """(lag, use smoothed): online, smoothed tag states are used only when they are
    fixed-lag (finite ``smooth_lag_s``); each row is then known that long after its time.
    Otherwise the filtered states, known at once."""
    if not (config.smoothed_tags and has_smoothed(tag_tracks)):
        return 0.0, False
    lag = np.asarray(tag_tracks.extra.get("smooth_lag_s", np.full(len(tag_tracks), np.inf)),
                     float)
    if len(lag) == 0 or not np.isfinite(lag).all():
        return 0.0, False
    return float(lag.max()), True


def match_online(tag_tracks: TagTracks, tracklets: Tracklets, params: MatchingParams | None,
                 config: MatchingConfig = MatchingConfig(), delay_s: float = 0.0,
                 window_s: float | None = None) -> Identities:
    """Replay a recording through :class:`OnlineMatcher`, frame by frame.

    For each frame time ``t_f`` (in order) the matcher is fed the tag and tracklet rows
    with ``t_s <= t_f + delay_s`` not fed before, and then decides that frame's rows.
    Where the tag tracks carry refined states (``UwbTrackerConfig.refine_lag_s``, a lag
    longer than the states used at once), each refined row is fed ``refine_lag_s``
    after its time and replaces the first distances of the moments it brackets.
    The decision for a frame therefore depends only on rows up to ``t_f + delay_s``, and
    is never revised.

    Args:
        tag_tracks: Tag states on the camera clock (rows without a state are left out).
        tracklets: Tracked people.
        params: The calibrated thresholds; None masks everyone.
        config: Settings.
        delay_s: How long a decision may wait for data (>= 0).
        window_s: The sliding window (default ``config.online_window_s``).

    Returns:
        One identity row per tracklet row, in the input order.
    """
    if delay_s < 0:
        raise ValueError("delay_s must be >= 0")
    R = len(tracklets)
    if params is None:
        return _all_masked(tracklets, _R_NOCAL)
    tag_tracks = tag_tracks.with_state()  # a reading without a state says nothing
    # Row-local preparation only (nothing here looks across time). Tag rows with
    # fixed-lag smoothed states are known ``lag`` after their time; tracklet rows once
    # their ground position is (``ground_lag_s``).
    tag_lag, use_smoothed = online_tag_lag(tag_tracks, config)
    ref = refined_states(tag_tracks)
    if ref is not None and not ref[2] > tag_lag:
        ref = None
    om = OnlineMatcher(params, config, window_s, tag_lag_s=tag_lag,
                       refine_lag_s=None if ref is None else ref[2])
    xy_all, cov_all = tag_states(tag_tracks, config.smoothed_tags if use_smoothed else False)
    tag_order = np.argsort(tag_tracks.t_s, kind="stable")
    tg_t = tag_tracks.t_s[tag_order]
    tg_avail = tg_t + tag_lag
    tg_id = tag_tracks.tag_id[tag_order]
    tg_xy = xy_all[tag_order]
    tg_cov = cov_all[tag_order]
    tg_used = used_mask(tag_tracks)[tag_order]
    if ref is not None:
        ok = np.isfinite(ref[0]).all(1)
        rf_idx = np.flatnonzero(ok)
        rf_idx = rf_idx[np.argsort(tag_tracks.t_s[rf_idx], kind="stable")]
        rf_t = tag_tracks.t_s[rf_idx]
        rf_avail = rf_t + ref[2]
        rf_id = tag_tracks.tag_id[rf_idx]
        rf_xy, rf_cov = ref[0][rf_idx], ref[1][rf_idx]
    row_order = np.argsort(tracklets.t_s, kind="stable")
    tr_t = tracklets.t_s[row_order]
    glag = np.asarray(tracklets.extra.get("ground_lag_s", np.zeros(R)), float)[row_order]
    glag = np.where(np.isfinite(glag), glag, 0.0)
    tr_avail = tr_t + glag
    avail_order = np.argsort(tr_avail, kind="stable")
    tr_id = tracklets.track_id[row_order]
    tr_xy = tracklets.xy_world_m[row_order]
    tr_box = tracklets.xyxy[row_order]
    tr_head = None if tracklets.head_xyxy is None else tracklets.head_xyxy[row_order]
    tr_cov = ground_covariances(tracklets, config.default_ground_var_m2)[row_order]
    names = np.full(R, "", object)
    conf = np.zeros(R)
    reason = np.full(R, _R_UNASSIGNED)
    frame_t, frame_start = np.unique(tr_t, return_index=True)
    frame_end = np.append(frame_start[1:], R)
    tag_ptr = row_ptr = ref_ptr = 0
    for t_f, a, b in zip(frame_t.tolist(), frame_start.tolist(), frame_end.tolist(),
                         strict=True):
        now = t_f + delay_s
        tag_hi = int(np.searchsorted(tg_avail, now, side="right"))
        row_hi = int(np.searchsorted(tr_avail[avail_order], now, side="right"))
        tags = None
        if tag_hi > tag_ptr:
            s = slice(tag_ptr, tag_hi)
            tags = (tg_t[s], tg_id[s], tg_xy[s], tg_cov[s], tg_used[s])
        rows = None
        if row_hi > row_ptr:
            s = avail_order[row_ptr:row_hi]
            s = s[np.argsort(tr_t[s], kind="stable")]
            rows = (tr_t[s], tr_id[s], tr_xy[s], tr_cov[s])
        refined = None
        if ref is not None:
            ref_hi = int(np.searchsorted(rf_avail, now + 1e-9, side="right"))
            if ref_hi > ref_ptr:
                s = slice(ref_ptr, ref_hi)
                refined = (rf_t[s], rf_id[s], rf_xy[s], rf_cov[s])
                ref_ptr = ref_hi
        om._update(now, tags, rows, refined)
        tag_ptr, row_ptr = tag_hi, row_hi
        n_, c_, r_ = om._decide(t_f, tr_id[a:b], tr_xy[a:b], tr_cov[a:b], tr_box[a:b],
                                None if tr_head is None else tr_head[a:b])
        idx = row_order[a:b]
        names[idx], conf[idx], reason[idx] = n_, c_, r_
    return _identities(tracklets, names, conf, reason)
