//! Hard capacity limits of the engine.
//!
//! A task spec may choose any budget up to these values. They bound the stack and static memory
//! a compiled task can claim on a constrained edge computer, and the worst-case work per tick.
//! The spec compiler (`rafail-spec`) rejects a spec beyond them with a message naming the limit.

/// Most entities (segmented objects, robot parts, environment elements) in one task.
pub const MAX_ENTITIES: usize = 8;
/// Most relationships in one task: every unique pair of [`MAX_ENTITIES`] entities.
pub const MAX_RELATIONSHIPS: usize = MAX_ENTITIES * (MAX_ENTITIES - 1) / 2;
/// Most points sampled from one entity for a pair cloud.
pub const MAX_POINTS_PER_ENTITY: usize = 512;
/// Most points in one observation (the whole segmented scene of one tick).
pub const MAX_OBSERVATION_POINTS: usize = 8192;
/// Largest k of the encoder's k-nearest-neighbour graph.
pub const MAX_KNN_K: usize = 32;
/// Most EdgeConv layers in the encoder.
pub const MAX_ENCODER_LAYERS: usize = 4;
/// Most hidden layers in an RND network or in the auxiliary estimator.
pub const MAX_MLP_LAYERS: usize = 4;
/// Widest layer (channels) of any network.
pub const MAX_WIDTH: usize = 512;
/// Largest latent size of the relationship encoder.
pub const MAX_LATENT: usize = 256;
/// Most consecutive firing ticks a spec may require before a relationship fires (10 s at 10 Hz).
pub const MAX_PERSISTENCE_TICKS: u16 = 100;
/// Largest `detection.evidence_ticks` (the time constant of the averaged statistic; 10 s at
/// 10 Hz).
pub const MAX_EVIDENCE_TICKS: u16 = 100;
/// Highest control rate in Hz.
pub const MAX_RATE_HZ: f32 = 1000.0;
/// Longest entity or task name in bytes (names become identifiers and file names).
pub const MAX_NAME_LEN: usize = 32;
/// Longest segmentation prompt in bytes.
pub const MAX_PROMPT_LEN: usize = 256;
/// Longest task description in bytes.
pub const MAX_DESCRIPTION_LEN: usize = 2048;
/// Entity index reserved for background and distractor points in observations.
pub const BACKGROUND_ENTITY: u8 = 255;
