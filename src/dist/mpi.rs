//! The collective over MPI (rsmpi on the system's MPI library), for `mpirun -n R` and `srun`.

use super::Collective;
use crate::error::{Error, Result};
use mpi::topology::{Communicator, SimpleCommunicator};
use mpi::traits::CommunicatorCollectives;

pub struct Mpi {
    world: SimpleCommunicator,
    // Finalises MPI when dropped, so it outlives every use of `world`.
    _universe: mpi::environment::Universe,
}

// MPI is initialised `Funneled`: only the thread that initialised it calls MPI. The trait
// asks for Send + Sync because the in-process ranks are threads; the training loop calls
// this one from the main thread only (the norms' sums run on the thread of the step).
unsafe impl Send for Mpi {}
unsafe impl Sync for Mpi {}

impl Mpi {
    /// MPI's world, once per process, whose launcher said it started `size` ranks (0: it did
    /// not say); a world of another size is an error, not a run of lone processes.
    pub fn world(size: usize) -> Result<Mpi> {
        let (universe, level) = mpi::initialize_with_threading(mpi::Threading::Funneled)
            .ok_or_else(|| Error::Invalid("MPI was initialised already".into()))?;
        if level < mpi::Threading::Funneled {
            return Err(Error::Invalid(format!("the MPI library gives threading {level:?}, not Funneled")));
        }
        let world = universe.world();
        if size != 0 && world.size() as usize != size {
            return Err(Error::Invalid(format!("the launcher started {size} ranks, MPI's world has {}", world.size())));
        }
        Ok(Mpi { world, _universe: universe })
    }
}

impl Collective for Mpi {
    fn rank(&self) -> usize {
        self.world.rank() as usize
    }
    fn size(&self) -> usize {
        self.world.size() as usize
    }
    fn all_gather_f64(&self, data: &[f64]) -> Result<Vec<f64>> {
        let mut all = vec![0f64; data.len() * self.size()];
        self.world.all_gather_into(data, &mut all[..]);
        Ok(all)
    }
    fn all_gather_f32(&self, data: &[f32]) -> Result<Vec<f32>> {
        let mut all = vec![0f32; data.len() * self.size()];
        self.world.all_gather_into(data, &mut all[..]);
        Ok(all)
    }
    fn abort(&self, msg: &str) {
        eprintln!("error: rank {} of {}: {msg}; stopping every rank", self.rank(), self.size());
        self.world.abort(1)
    }
}
