//! Observations from the wire: checked, then decoded off the async workers.

use std::sync::Arc;

use ata_backend_core::{BackendInfo, Observation};
use ata_proto::DecodeLimits;
use ata_proto::convert::{
    check_observation, needs_decoding, observation_from_proto, precheck_observation,
};
use ata_proto::v1 as pb;
use tokio::sync::Semaphore;

use crate::error::ServeError;
use crate::pipeline::ObservationSource;

/// Decodes wire observations under the server's limits, at most one image decode per CPU at
/// once; shared by the transports.
pub(crate) struct Decoder {
    limits: DecodeLimits,
    permits: Semaphore,
}

impl Decoder {
    /// A decoder under `limits`.
    pub(crate) fn new(limits: DecodeLimits) -> Arc<Self> {
        let cpus = std::thread::available_parallelism().map_or(1, usize::from);
        Arc::new(Self { limits, permits: Semaphore::new(cpus) })
    }

    /// `observation`, to be decoded when its step runs.
    pub(crate) fn wire(self: &Arc<Self>, observation: pb::Observation) -> WireObservation {
        WireObservation { decoder: Arc::clone(self), observation }
    }
}

/// An `ata.v1.Observation` as received.
pub(crate) struct WireObservation {
    decoder: Arc<Decoder>,
    observation: pb::Observation,
}

#[async_trait::async_trait]
impl ObservationSource for WireObservation {
    /// Names, counts and declared sizes are checked before any image is decoded; PNG and
    /// JPEG frames are decoded on a blocking thread, never on the async workers that serve
    /// other calls.
    async fn decode(self, info: &BackendInfo) -> Result<Observation, ServeError> {
        let Self { decoder, observation } = self;
        let limits = decoder.limits;
        let invalid = |e| ServeError::from_field(e, "observation");
        precheck_observation(&observation, info, &limits).map_err(invalid)?;
        let obs = if needs_decoding(&observation) {
            let _permit = decoder
                .permits
                .acquire()
                .await
                .map_err(|_| ServeError::Unavailable("the server is shutting down".into()))?;
            tokio::task::spawn_blocking(move || observation_from_proto(observation, &limits))
                .await
                .map_err(|e| ServeError::Internal(format!("image decoding: {e}")))?
        } else {
            observation_from_proto(observation, &limits)
        };
        let obs = obs.map_err(invalid)?;
        check_observation(&obs, info).map_err(invalid)?;
        Ok(obs)
    }
}
