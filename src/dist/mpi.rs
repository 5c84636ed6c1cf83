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
    /// MPI's world, once per process; None when this process was not started by an MPI
    /// launcher with more than one rank (a plain `mbf-pipe train` is one process).
    pub fn world() -> Result<Option<Mpi>> {
        if std::env::var_os("OMPI_COMM_WORLD_SIZE").is_none()
            && std::env::var_os("PMI_SIZE").is_none()
            && std::env::var_os("PMIX_RANK").is_none()
        {
            return Ok(None);
        }
        let (universe, level) = mpi::initialize_with_threading(mpi::Threading::Funneled)
            .ok_or_else(|| Error::Invalid("MPI was initialised already".into()))?;
        if level < mpi::Threading::Funneled {
            return Err(Error::Invalid(format!("the MPI library gives threading {level:?}, not Funneled")));
        }
        let world = universe.world();
        Ok(Some(Mpi { world, _universe: universe }))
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
