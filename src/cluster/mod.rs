//! Beyond one machine (paper section 4.4): the static distribution of bricks among ranks, and
//! the fixed-point partial images that ranks sum into the image. The MPI transport lives in the
//! `fvtool` binary behind the `mpi` feature.

pub mod partial;
pub mod partition;
