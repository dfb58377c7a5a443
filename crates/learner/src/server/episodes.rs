//! Episode figures the learner can vouch for. A rollout's `episodes` are the actor's claims;
//! the learner recomputes each from the rewards and end flags it received, per environment
//! and across the session's consecutive rollouts, and keeps only what the data prove:
//!
//! - each end flag (terminated or truncated) must have one claim, in (t, b) order, and no
//!   claim may come without one;
//! - a claimed episode that began inside the session must have exactly the steps seen since
//!   that environment's previous end, and a return equal to the sum of their rewards (up to
//!   f32 rounding of the rewards on the wire): it is counted;
//! - only the first episode of each environment in a session can have begun before it (an
//!   actor that reconnected mid-episode); if it claims more steps than the session has seen,
//!   it cannot be checked and is not counted (`episodes_unverified`); fewer is a forgery.
//!
//! A rollout that breaks any rule is refused (`forged_episodes`, INVALID_ARGUMENT) and changes
//! nothing: a client that never stepped an environment cannot move `mean_return_last20`.

/// The relative tolerance on a claimed return: the rewards travel as f32, an actor sums them
/// (or the f64 rewards they came from) in f64.
const RELATIVE_TOLERANCE: f64 = 1e-4;

/// Per environment of one session: the return and steps since its last end.
#[derive(Debug, Clone)]
pub struct EpisodeLedger {
    ret: Vec<f64>,
    abs: Vec<f64>,
    len: Vec<u64>,
    /// No end seen yet in this session: the current episode may have begun before it.
    first: Vec<bool>,
}

/// What a rollout's claims came to.
#[derive(Debug, Clone, PartialEq)]
pub struct Verified {
    /// The episodes the data prove, as claimed: (return, length).
    pub counted: Vec<(f64, u32)>,
    /// Episodes that began before the session (not counted).
    pub unverified: u64,
}

impl EpisodeLedger {
    /// A ledger for `b` environments at the start of a session.
    pub fn new(b: usize) -> Self {
        Self { ret: vec![0.0; b], abs: vec![0.0; b], len: vec![0; b], first: vec![true; b] }
    }

    /// Checks the claims of one rollout (`t × b` rewards and flags, row-major) and, if they
    /// hold, moves the ledger past it; on a forgery the ledger is unchanged and the error says
    /// what is wrong.
    pub fn verify(
        &mut self,
        b: usize,
        rewards: &[f32],
        terminated: &[bool],
        truncated: &[bool],
        claims: &[(f64, u32)],
    ) -> Result<Verified, String> {
        if b != self.ret.len() {
            return Err(format!("{b} environments, the session began with {}", self.ret.len()));
        }
        let mut next = self.clone();
        let mut out = Verified { counted: Vec::new(), unverified: 0 };
        let mut claims_left = claims.iter().enumerate();
        for (k, &r) in rewards.iter().enumerate() {
            let i = k % b;
            next.ret[i] += r as f64;
            next.abs[i] += (r as f64).abs();
            next.len[i] += 1;
            if !(terminated[k] || truncated[k]) {
                continue;
            }
            let Some((j, &(claimed, length))) = claims_left.next() else {
                return Err(format!(
                    "an episode ends at step {} of environment {i} with no episode claimed",
                    k / b
                ));
            };
            let seen = next.len[i];
            if length as u64 == seen {
                let tolerance = RELATIVE_TOLERANCE * (1.0 + next.abs[i]);
                if !((claimed - next.ret[i]).abs() <= tolerance) {
                    return Err(format!(
                        "episodes[{j}] claims a return of {claimed:?} over {length} steps; its rewards sum to {:?}",
                        next.ret[i]
                    ));
                }
                out.counted.push((claimed, length));
            } else if next.first[i] && length as u64 > seen {
                out.unverified += 1;
            } else {
                return Err(format!(
                    "episodes[{j}] claims {length} steps; environment {i} stepped {seen} since its last episode ended"
                ));
            }
            next.ret[i] = 0.0;
            next.abs[i] = 0.0;
            next.len[i] = 0;
            next.first[i] = false;
        }
        if let Some((j, _)) = claims_left.next() {
            return Err(format!("{} episodes claimed, {j} ended in the rollout", claims.len()));
        }
        *self = next;
        Ok(out)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// Two environments, three steps per rollout.
    fn flags(ends: &[usize]) -> Vec<bool> {
        (0..6).map(|k| ends.contains(&k)).collect()
    }

    #[test]
    fn episodes_are_counted_only_as_the_rewards_prove_them() {
        let mut l = EpisodeLedger::new(2);
        let r = [1.0f32; 6];
        // Env 1 ends at step 1 (k = 3) after 2 steps: verifiable from the session's start.
        let v = l.verify(2, &r, &flags(&[3]), &flags(&[]), &[(2.0, 2)]).unwrap();
        assert_eq!(v, Verified { counted: vec![(2.0, 2)], unverified: 0 });
        // Env 0 ends after 10 steps, 4 of them in the session: began before it, not counted.
        // Env 1 ends again after 3 steps (1 in the last rollout + 2 here) with return 3.
        let v = l.verify(2, &r, &flags(&[2, 3]), &flags(&[]), &[(10.0, 10), (3.0, 3)]).unwrap();
        assert_eq!(v, Verified { counted: vec![(3.0, 3)], unverified: 1 });
        // From now on every episode must be exact.
        let before = l.clone();
        let e = l.verify(2, &r, &flags(&[4]), &flags(&[]), &[(1e308, 4)]).unwrap_err();
        assert!(e.contains("of 1e308 over 4 steps") && e.contains("sum to 4.0"), "{e}");
        let e = l.verify(2, &r, &flags(&[4]), &flags(&[]), &[(9.0, 9)]).unwrap_err();
        assert!(e.contains("stepped 4"), "{e}");
        let e = l.verify(2, &r, &flags(&[]), &flags(&[]), &[(1.0, 1)]).unwrap_err();
        assert!(e.contains("1 episodes claimed, 0 ended"), "{e}");
        let e = l.verify(2, &r, &flags(&[]), &flags(&[4]), &[]).unwrap_err();
        assert!(e.contains("no episode claimed"), "{e}");
        assert_eq!(l.len, before.len, "a refused rollout changes nothing");
        // A truncation counts as an end; f32 rounding is tolerated.
        let v = l.verify(2, &[0.1; 6], &flags(&[]), &flags(&[4]), &[(1.3, 4)]).unwrap();
        assert_eq!(v.counted.len(), 1);
        assert!(l.verify(2, &r, &flags(&[]), &flags(&[]), &[]).is_ok());
        assert!(l.verify(3, &[1.0; 9], &[false; 9], &[false; 9], &[]).is_err(), "another B");
    }
}
