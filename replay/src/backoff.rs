//! Replay slows clients that keep sending what it refuses. Refusing a
//! message costs replay a fraction of a millisecond (a new insert stream each
//! time, since a refusal ends the stream); a client looping on bad chunks —
//! a broken actor, a hostile one holding the token — would otherwise take
//! that from every valid producer on the host.
//!
//! Refusals are counted in a row per offender: a connection that has had an
//! insert stream accepted counts on its own; every other connection shares
//! one count, so that a client opening a new connection for each bad message
//! is slowed too. After `k` refusals in a row, an offender starts at most one
//! insert stream per [`penalty`]`(k)` (1 ms, doubling, at most 1 s); streams
//! opened meanwhile wait their turn, without CPU, but none longer than
//! [`LONGEST_WAIT`], so that a flood of streams opened together cannot lock a
//! new producer out for minutes. While a stream waits, HTTP/2 flow control
//! bounds what its sender can have buffered in replay (replay's 256 KiB
//! stream window). An accepted stream clears
//! its connection's own count, and [`FORGET_AFTER`] without a refusal
//! clears any. Connections with accepted streams never wait for others'
//! refusals, so valid producers keep their pace through a flood; a new one
//! that connects during a flood waits its turn for its first stream.
//! Refusals are still answered and counted one by one
//! (`InfoResponse.refused`).

use std::collections::{HashMap, HashSet};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The wait after the first refusal.
const FIRST_PENALTY: Duration = Duration::from_millis(1);
/// The longest wait between two streams of an offender.
const MAX_PENALTY: Duration = Duration::from_secs(1);
/// The longest any stream waits for its turn.
pub const LONGEST_WAIT: Duration = Duration::from_secs(2);
/// An offender without a refusal for this long starts afresh.
pub const FORGET_AFTER: Duration = Duration::from_secs(10);
/// Entries kept before the forgotten ones are swept out, and connections
/// remembered as accepted (more are forgotten all at once, which only
/// costs them a turn during a flood).
const KEEP_AT_MOST: usize = 4096;

/// The least time between two insert streams of an offender after `strikes`
/// refusals in a row.
pub fn penalty(strikes: u32) -> Duration {
    match strikes {
        0 => Duration::ZERO,
        k => FIRST_PENALTY.saturating_mul(1 << (k - 1).min(20)).min(MAX_PENALTY),
    }
}

/// Whose refusals a stream's refusal counts with.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
enum Offender {
    /// A connection that has had an insert stream accepted.
    Accepted(SocketAddr),
    /// Every connection that has not.
    Unproven,
}

#[derive(Clone, Copy)]
struct Strikes {
    /// Refusals in a row.
    count: u32,
    last_refusal: Instant,
    /// When this offender's next insert stream may start.
    next_start: Instant,
}

#[derive(Default)]
struct Ledger {
    strikes: HashMap<Offender, Strikes>,
    accepted: HashSet<SocketAddr>,
}

impl Ledger {
    fn offender(&self, peer: SocketAddr) -> Offender {
        if self.accepted.contains(&peer) { Offender::Accepted(peer) } else { Offender::Unproven }
    }
}

/// Refusals in a row per offender; cheap to clone (one shared ledger).
#[derive(Clone, Default)]
pub struct RefusalBackoff {
    ledger: Arc<Mutex<Ledger>>,
}

impl RefusalBackoff {
    fn lock(&self) -> std::sync::MutexGuard<'_, Ledger> {
        self.ledger.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// How long an insert stream that `peer` opens at `now` waits before
    /// replay reads it; takes its turn, so streams opened together wait one
    /// after another.
    pub fn turn(&self, peer: SocketAddr, now: Instant) -> Duration {
        let mut ledger = self.lock();
        let offender = ledger.offender(peer);
        let Some(s) = ledger.strikes.get_mut(&offender) else { return Duration::ZERO };
        if now.duration_since(s.last_refusal) >= FORGET_AFTER {
            ledger.strikes.remove(&offender);
            return Duration::ZERO;
        }
        let start = s.next_start.max(now).min(now + LONGEST_WAIT);
        s.next_start = start + penalty(s.count);
        start - now
    }

    /// `peer`'s stream was refused at `now`.
    pub fn refused(&self, peer: SocketAddr, now: Instant) {
        let mut ledger = self.lock();
        if ledger.strikes.len() >= KEEP_AT_MOST {
            ledger.strikes.retain(|_, s| now.duration_since(s.last_refusal) < FORGET_AFTER);
        }
        let offender = ledger.offender(peer);
        let s = ledger.strikes.entry(offender).or_insert(Strikes { count: 0, last_refusal: now, next_start: now });
        if now.duration_since(s.last_refusal) >= FORGET_AFTER {
            s.count = 0;
        }
        s.count = s.count.saturating_add(1);
        s.last_refusal = now;
        s.next_start = s.next_start.max(now + penalty(s.count));
    }

    /// `peer`'s stream was accepted: its connection counts on its own from
    /// now on, starting afresh.
    pub fn accepted(&self, peer: SocketAddr) {
        let mut ledger = self.lock();
        if !ledger.accepted.contains(&peer) && ledger.accepted.len() >= KEEP_AT_MOST {
            ledger.accepted.clear();
        }
        ledger.accepted.insert(peer);
        ledger.strikes.remove(&Offender::Accepted(peer));
    }

    #[cfg(test)]
    fn tracked(&self) -> usize {
        self.lock().strikes.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn peer(port: u16) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, 1], port))
    }

    #[test]
    fn the_penalty_doubles_from_a_millisecond_to_a_second() {
        let ms = |k| penalty(k).as_millis();
        assert_eq!(
            [ms(0), ms(1), ms(2), ms(3), ms(10), ms(11), ms(40), ms(u32::MAX)],
            [0, 1, 2, 4, 512, 1000, 1000, 1000]
        );
    }

    #[test]
    fn an_accepted_connection_waits_after_its_own_refusals_only_and_starts_afresh_once_accepted() {
        let backoff = RefusalBackoff::default();
        let t0 = Instant::now();
        backoff.accepted(peer(1));
        backoff.accepted(peer(2));
        assert_eq!(backoff.turn(peer(1), t0), Duration::ZERO, "nothing refused yet");
        for _ in 0..3 {
            backoff.refused(peer(1), t0);
        }
        // Three in a row: its next stream waits 4 ms, the one after 4 more.
        assert_eq!(backoff.turn(peer(1), t0), penalty(3));
        assert_eq!(backoff.turn(peer(1), t0), 2 * penalty(3));
        assert_eq!(backoff.turn(peer(2), t0), Duration::ZERO, "another accepted connection does not wait");
        assert_eq!(backoff.turn(peer(3), t0), Duration::ZERO, "nor does a new one");
        backoff.accepted(peer(1));
        assert_eq!(backoff.turn(peer(1), t0), Duration::ZERO);
        assert_eq!(backoff.tracked(), 0);
    }

    #[test]
    fn new_connections_share_one_count_so_reconnecting_does_not_escape_it() {
        let backoff = RefusalBackoff::default();
        let t0 = Instant::now();
        backoff.accepted(peer(1));
        for port in 100..105 {
            backoff.refused(peer(port), t0);
        }
        assert_eq!(backoff.turn(peer(200), t0), penalty(5), "a connection never seen before takes the shared turn");
        assert_eq!(backoff.turn(peer(201), t0), 2 * penalty(5));
        assert_eq!(backoff.turn(peer(1), t0), Duration::ZERO, "a producer accepted before does not wait");
        // A new producer accepted during the flood counts on its own from then.
        backoff.accepted(peer(200));
        assert_eq!(backoff.turn(peer(200), t0), Duration::ZERO);
        assert_eq!(backoff.turn(peer(202), t0), 3 * penalty(5), "the flood's count is not cleared by it");
    }

    #[test]
    fn streams_opened_together_take_turns_of_at_most_the_longest_wait() {
        let backoff = RefusalBackoff::default();
        let t0 = Instant::now();
        for port in 0..20 {
            backoff.refused(peer(port), t0);
        }
        let waits: Vec<Duration> = (100..105).map(|port| backoff.turn(peer(port), t0)).collect();
        let second = Duration::from_secs(1);
        assert_eq!(waits, [second, 2 * second, LONGEST_WAIT, LONGEST_WAIT, LONGEST_WAIT]);
    }

    #[test]
    fn a_stream_opened_after_its_turn_does_not_wait() {
        let backoff = RefusalBackoff::default();
        let t0 = Instant::now();
        backoff.refused(peer(1), t0);
        assert_eq!(backoff.turn(peer(1), t0 + Duration::from_millis(5)), Duration::ZERO);
    }

    #[test]
    fn refusals_are_forgotten_after_a_quiet_spell_and_swept_out() {
        let backoff = RefusalBackoff::default();
        let t0 = Instant::now();
        for _ in 0..12 {
            backoff.refused(peer(1), t0);
        }
        let later = t0 + FORGET_AFTER;
        assert_eq!(backoff.turn(peer(1), later), Duration::ZERO);
        backoff.refused(peer(1), later);
        assert_eq!(backoff.turn(peer(1), later), penalty(1), "counting starts again at one");
        for port in 0..KEEP_AT_MOST as u16 {
            backoff.accepted(peer(port));
            backoff.refused(peer(port), t0);
        }
        backoff.refused(peer(9), later + FORGET_AFTER);
        assert!(backoff.tracked() < 4, "the forgotten offenders were swept out: {}", backoff.tracked());
    }
}
