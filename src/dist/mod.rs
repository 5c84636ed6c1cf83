//! Collectives for data-parallel training: R ranks each run their slice of a batch, and the
//! sums that span the batch (the norms' moments and their backward sums, the gradients, the
//! logged loss) are taken over all ranks. Every sum gathers each rank's values and adds them
//! in rank order on every rank, so the result is the same bits on all ranks and in every run,
//! whatever the timing. One process is [`Single`] (no communication at all); [`local`] makes
//! R ranks as threads of one process (the tests); `mpi` (the cargo feature) runs over MPI.

#[cfg(feature = "mpi")]
pub mod mpi;

use crate::error::{Error, Result};
use std::cell::{Cell, RefCell};
use std::sync::{Arc, Condvar, Mutex};

/// A collective as the ranks' code holds it.
pub type Dist = Arc<dyn Collective>;

pub trait Collective: Send + Sync {
    fn rank(&self) -> usize;
    fn size(&self) -> usize;
    /// Every rank's `data` (the same length on each), concatenated in rank order.
    fn all_gather_f64(&self, data: &[f64]) -> Result<Vec<f64>>;
    fn all_gather_f32(&self, data: &[f32]) -> Result<Vec<f32>>;
    /// This rank failed with `msg`: stop the other ranks rather than leave them waiting.
    fn abort(&self, msg: &str);
}

/// One process: rank 0 of 1.
pub struct Single;

impl Collective for Single {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn all_gather_f64(&self, data: &[f64]) -> Result<Vec<f64>> {
        Ok(data.to_vec())
    }
    fn all_gather_f32(&self, data: &[f32]) -> Result<Vec<f32>> {
        Ok(data.to_vec())
    }
    fn abort(&self, _msg: &str) {}
}

/// The collective of this process: MPI's world when an MPI launcher (mpirun, srun) started
/// it with the `mpi` feature built in, else one process. Started by a launcher without the
/// feature, each process would train the whole batch into the same files: an error.
pub fn launched() -> Result<Dist> {
    let Some(size) = launcher_size() else { return Ok(Arc::new(Single)) };
    #[cfg(feature = "mpi")]
    return Ok(Arc::new(mpi::Mpi::world(size)?));
    #[cfg(not(feature = "mpi"))]
    match size {
        1 => Ok(Arc::new(Single)),
        _ => Err(Error::Invalid(format!(
            "started as one of {size} MPI ranks, but this mbf-pipe was built without `--features mpi`"
        ))),
    }
}

/// The ranks a launcher says it started: Open MPI's mpirun, a PMI launch, or srun's tasks
/// (a plain `srun -n 2` without `--mpi=pmix` then fails MPI's size check instead of running
/// two lone trainers over the same files); 0 for a PMIx launch that does not say; None when
/// no launcher started this process.
fn launcher_size() -> Option<usize> {
    let var = |v: &str| std::env::var(v).ok()?.parse::<usize>().ok();
    var("OMPI_COMM_WORLD_SIZE")
        .or_else(|| var("PMI_SIZE"))
        .or_else(|| var("SLURM_STEP_NUM_TASKS"))
        .or_else(|| var("PMIX_RANK").map(|_| 0))
}

/// The element-wise sum over ranks of `data`, added in rank order in f64.
pub fn sum_f64(c: &dyn Collective, data: &[f64]) -> Result<Vec<f64>> {
    count_sent(std::mem::size_of_val(data));
    let all = c.all_gather_f64(data)?;
    Ok(add_ranks(&all, data.len(), |v| *v))
}

/// [`sum_f64`] of f32 values (half the bytes on the wire), added in f64 and rounded once.
pub fn sum_f32(c: &dyn Collective, data: &[f32]) -> Result<Vec<f32>> {
    count_sent(std::mem::size_of_val(data));
    let all = c.all_gather_f32(data)?;
    Ok(add_ranks(&all, data.len(), |v| *v as f64).into_iter().map(|v| v as f32).collect())
}

/// Every rank's `data`, as one Vec per rank in rank order.
pub fn gather_f64(c: &dyn Collective, data: &[f64]) -> Result<Vec<Vec<f64>>> {
    count_sent(std::mem::size_of_val(data));
    Ok(c.all_gather_f64(data)?.chunks(data.len().max(1)).map(<[f64]>::to_vec).collect())
}

fn add_ranks<T>(all: &[T], n: usize, f: impl Fn(&T) -> f64) -> Vec<f64> {
    let mut out = vec![0f64; n];
    for part in all.chunks(n.max(1)) {
        for (o, v) in out.iter_mut().zip(part) {
            *o += f(v);
        }
    }
    out
}

thread_local! {
    /// The collective of the training step running on this thread ([`scoped`]).
    static CURRENT: RefCell<Option<Dist>> = const { RefCell::new(None) };
    /// Bytes this thread has given to collectives ([`bytes_sent`]).
    static SENT: Cell<u64> = const { Cell::new(0) };
}

fn count_sent(bytes: usize) {
    SENT.with(|s| s.set(s.get() + bytes as u64));
}

/// Bytes this thread (a rank) has contributed to collectives so far: what each rank sends per
/// step is the difference across the step (an all-gather delivers it to R - 1 others).
pub fn bytes_sent() -> u64 {
    SENT.with(Cell::get)
}

/// Runs f with `c` as the collective of the norms' batch statistics on this thread. A scope,
/// not an argument, because the norms sit under every block's forward and in candle's
/// backward; outside it (validation, inference) the statistics are the process's own.
pub fn scoped<R>(c: &Dist, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<Dist>);
    impl Drop for Restore {
        fn drop(&mut self) {
            CURRENT.with(|cur| *cur.borrow_mut() = self.0.take());
        }
    }
    let active = (c.size() > 1).then(|| c.clone());
    let _restore = Restore(CURRENT.with(|cur| std::mem::replace(&mut *cur.borrow_mut(), active)));
    f()
}

/// The collective of the step running on this thread, when it has more than one rank.
pub fn current() -> Option<Dist> {
    CURRENT.with(|c| c.borrow().clone())
}

/// The number of ranks the current step's batch is split over (1 outside [`scoped`]).
pub fn ranks() -> usize {
    current().map_or(1, |c| c.size())
}

/// R ranks as threads of one process, for tests of the distributed path without MPI.
pub fn local(size: usize) -> Vec<Dist> {
    let shared = Arc::new(Board { state: Mutex::new(BoardState::default()), turn: Condvar::new(), size });
    (0..size).map(|rank| Arc::new(Local { rank, board: shared.clone() }) as Dist).collect()
}

struct Local {
    rank: usize,
    board: Arc<Board>,
}

/// The ranks' exchange: a round's contributions, collected, then read by all before the next
/// round opens. A failed rank's message ends every wait.
struct Board {
    state: Mutex<BoardState>,
    turn: Condvar,
    size: usize,
}

#[derive(Default)]
struct BoardState {
    round: u64,
    parts: Vec<Option<Vec<f64>>>,
    /// Ranks that have read the current round's result.
    read: usize,
    failed: Option<String>,
}

impl Local {
    fn exchange(&self, data: Vec<f64>) -> Result<Vec<f64>> {
        let b = &*self.board;
        let fail = |s: &BoardState| Error::Invalid(s.failed.clone().unwrap_or_default());
        let mut s = b.state.lock().map_err(|_| Error::Invalid("a rank panicked".into()))?;
        // Wait until the previous round has been read by everyone.
        while s.read != 0 && s.failed.is_none() {
            s = b.turn.wait(s).map_err(|_| Error::Invalid("a rank panicked".into()))?;
        }
        if s.failed.is_some() {
            return Err(fail(&s));
        }
        if s.parts.is_empty() {
            s.parts = vec![None; b.size];
        }
        if let Some(other) = s.parts.iter().flatten().find(|p| p.len() != data.len()) {
            // Ranks out of step (a different op's sums): as fatal as MPI's truncation error.
            let msg = format!("rank {} gives {} values to a gather of {}", self.rank, data.len(), other.len());
            s.failed = Some(msg.clone());
            b.turn.notify_all();
            return Err(Error::Invalid(msg));
        }
        s.parts[self.rank] = Some(data);
        let round = s.round;
        b.turn.notify_all();
        while s.round == round && s.parts.iter().any(Option::is_none) && s.failed.is_none() {
            s = b.turn.wait(s).map_err(|_| Error::Invalid("a rank panicked".into()))?;
        }
        if s.failed.is_some() {
            return Err(fail(&s));
        }
        let all: Vec<f64> = s.parts.iter().flat_map(|p| p.as_deref().unwrap_or_default()).copied().collect();
        s.read += 1;
        if s.read == b.size {
            // The last reader opens the next round.
            s.read = 0;
            s.round += 1;
            s.parts.clear();
            b.turn.notify_all();
        }
        Ok(all)
    }
}

impl Collective for Local {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.board.size
    }
    fn all_gather_f64(&self, data: &[f64]) -> Result<Vec<f64>> {
        self.exchange(data.to_vec())
    }
    fn all_gather_f32(&self, data: &[f32]) -> Result<Vec<f32>> {
        // f32 -> f64 -> f32 is exact.
        Ok(self.exchange(data.iter().map(|&v| v as f64).collect())?.into_iter().map(|v| v as f32).collect())
    }
    fn abort(&self, msg: &str) {
        if let Ok(mut s) = self.board.state.lock() {
            s.failed.get_or_insert_with(|| format!("rank {} failed: {msg}", self.rank));
            self.board.turn.notify_all();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sums in rank order are the same bits on every rank, rounds do not mix, and a failed
    /// rank ends the others' waits with its message.
    #[test]
    fn local_ranks_sum_in_rank_order_and_stop_on_a_failure() {
        let ranks = local(3);
        let results: Vec<Vec<Vec<f64>>> = std::thread::scope(|s| {
            let hs: Vec<_> = ranks
                .iter()
                .map(|c| {
                    s.spawn(move || {
                        (0..20)
                            .map(|round| {
                                let x = [c.rank() as f64 * 0.1 + round as f64, 1e16, -1e16];
                                sum_f64(c.as_ref(), &x).unwrap()
                            })
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (round, sum) in results[0].iter().enumerate() {
            let want = ((0.0 + round as f64) + (0.1 + round as f64)) + (0.2 + round as f64);
            assert_eq!(sum[0].to_bits(), want.to_bits(), "round {round}");
            assert_eq!(sum[1..], [3e16, -3e16]);
        }
        assert!(results.iter().all(|r| *r == results[0]), "ranks disagree");
        let ranks = local(2);
        let err = std::thread::scope(|s| {
            let waiting = s.spawn(|| sum_f32(ranks[1].as_ref(), &[1.0]));
            ranks[0].abort("cannot read shard 3");
            waiting.join().unwrap()
        });
        assert!(err.unwrap_err().to_string().contains("rank 0 failed: cannot read shard 3"));
    }
}
