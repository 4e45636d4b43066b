//! The policy-backend trait and its plain domain types: no async runtime, no gRPC.
//!
//! The middleware talks to every policy (in-process mock, remote gRPC server, embedded
//! runtime) through [`Backend`]. Observations reach a backend already decoded and validated.

mod error;
pub mod limits;
mod types;

use std::sync::Arc;

pub use error::BackendError;
pub use limits::clip;
pub use types::{
    ActionChunk, AttentionRequest, BackendInfo, CallContext, CameraAttention, CameraInput,
    CameraSpec, Observation, PredictRequest, RgbImage, RobotState, TokenLayout,
};

pub use ata_guidance::{EefPose, GuidanceError, ImageTransform, Orientation, PinholeCamera};

/// A policy server the middleware can drive: model description, prediction and the attention
/// probe. Implementations must be safe to call concurrently and to call again after an error.
#[async_trait::async_trait]
pub trait Backend: Send + Sync {
    /// Describes the model. Also the deep health check: `Ok` means the backend answers.
    async fn info(&self) -> Result<BackendInfo, BackendError>;

    /// Runs the policy on a (guided) observation.
    async fn predict(&self, request: PredictRequest<'_>) -> Result<ActionChunk, BackendError>;

    /// The attention of the last query token at `request.layer` over each requested camera's
    /// image tokens (on the unguided observation).
    async fn attention(
        &self,
        request: AttentionRequest<'_>,
    ) -> Result<Vec<CameraAttention>, BackendError>;
}

#[async_trait::async_trait]
impl<B: Backend + ?Sized> Backend for Arc<B> {
    async fn info(&self) -> Result<BackendInfo, BackendError> {
        (**self).info().await
    }

    async fn predict(&self, request: PredictRequest<'_>) -> Result<ActionChunk, BackendError> {
        (**self).predict(request).await
    }

    async fn attention(
        &self,
        request: AttentionRequest<'_>,
    ) -> Result<Vec<CameraAttention>, BackendError> {
        (**self).attention(request).await
    }
}
