//! The detector: one compiled task's complete per-tick computation (METHOD.md section 1), sized
//! by const parameters and allocation-free after start-up.
//!
//! # Instantiation
//! Stable Rust has no arithmetic on const parameters in types, so every size the storage needs
//! is its own parameter; the root crate's `build.rs` instantiates the engine once per compiled
//! task (`rafail::pickplace::Detector` is `Detector<ENTITIES, RELATIONSHIPS, ...>` with that
//! task's capacities). [`Detector::init`] checks that the parameters match the task table, so a
//! mismatched pairing fails at start-up, not during a tick.
//!
//! # Memory
//! A detector holds all weights and buffers, a few MiB for the shipped tasks (pickplace and
//! uprighting 2.4 MiB, pouring 3.4 MiB), so it never lives on the stack. [`Detector::init`] initialises it in place in any
//! `MaybeUninit` slot without a stack temporary:
//!
//! ```text
//! // no heap: a static in .bss (zero-initialised memory, nothing copied)
//! static mut SLOT: MaybeUninit<pickplace::Detector> = MaybeUninit::uninit();
//! let detector = pickplace::Detector::init(unsafe { &mut *addr_of_mut!(SLOT) }, &pickplace::TASK)?;
//! // with std: one allocation at start-up
//! let mut detector = pickplace::Detector::boxed(&pickplace::TASK)?;
//! ```
//!
//! # A tick
//! [`Detector::evaluate`] takes the newest observation (or none) and the scheduler slot and
//! returns the tick's [`TickReport`]:
//!
//! 1. Stale input: no observation, or one whose `seq` is not above the last evaluated one. The
//!    tick is reported [`TickStatus::Stale`], nothing is evaluated, the latched alarm is kept.
//! 2. The points are validated and grouped by entity ([`crate::pair`]); an entity below
//!    `min_points_per_entity` is unobserved.
//! 3. Importance and progress: the policy's (finite values clamped into `[0, 1]`), with the
//!    auxiliary estimator ([`crate::estimator`]) filling in what is missing or non-finite; with
//!    `detection.monotone_progress` the progress used is the episode's highest so far (the
//!    progress regression still reads each tick's own, [`Detector::tick_progress`]).
//! 4. Per relationship with both entities observed: pair cloud, DGCNN latent
//!    ([`crate::encoder`]), FiLM-RND score ([`crate::rnd`]), decision ([`crate::decision`]);
//!    with `detection.evidence_ticks > 1` on the moving average of the gated score
//!    ([`decision::Evidence`], which decays while the relationship is unobserved).
//! 5. The persistence: a relationship fires once its rule held on `persistence_ticks`
//!    consecutive evaluated ticks ([`decision::Streak`]). With `detection.combine = "sum"` the
//!    detector's rule is instead the relationships' summed share of their thresholds over 1,
//!    with one streak, and the largest share fires ([`decision::fire_summed`]).
//! 6. The firing relationship (highest ratio) and the episode latch.
//!
//! Relationships in spec order, a fixed operation order: the same observations give the same
//! reports, also when `Detector::evaluate_parallel` (`std`) shares the scoring among worker
//! threads (the decisions stay on the calling thread, in spec order). [`Detector::reset`] starts a new episode.

use core::mem::MaybeUninit;
use core::sync::atomic::{AtomicU32, Ordering};

use crate::bundle::{self, BundleError, Name, Reader, Section, Shape};
use crate::decision::{self, Evidence, Latch, ProgressRegression, Streak};
use crate::encoder::Encoder;
use crate::estimator::{self, AuxScratch};
use crate::kernels::SimdLevel;
use crate::layout::{
    self, AuxLayout, CapacityError, EncoderLayout, MAX_AUX_INPUTS, RndLayout, Widths,
};
use crate::limits::MAX_RELATIONSHIPS;
use crate::networks::{NativeOnly, Networks};
use crate::observation::Observation;
use crate::pair::Scene;
use crate::plan::Plan;
use crate::report::{InputReport, RelationshipReport, Source, TickReport, TickStatus, TickTiming};
use crate::rnd::{self, RndScratch};
use crate::schedule::{Engine, Slot};
use crate::tables::{GateMode, TaskTable};
#[cfg(feature = "std")]
use crate::workers::{Workers, WorkersError};

/// One tick's relationship work for a lane: `job(encoder, scratch, i)` scores the `i`-th
/// observed relationship.
pub(crate) type Job<'a, Enc> = dyn Fn(&mut Enc, &mut RndScratch, usize) + Sync + 'a;

/// Runs a tick's relationship jobs on several lanes (the `std` worker pool); lane 0 is the
/// calling thread with the detector's own encoder.
pub(crate) trait Fanout<Enc> {
    /// Runs `job` for every item `0..count`; returns when all are done.
    fn run(&mut self, main: &mut Enc, scratch: &mut RndScratch, count: usize, job: &Job<'_, Enc>);
}

/// Episode counters since the last [`Detector::reset`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EpisodeStats {
    /// Ticks seen.
    pub ticks: u64,
    /// Ticks evaluated.
    pub evaluated: u64,
    /// Stale ticks.
    pub stale: u64,
    /// Relationship evaluations skipped for an unobserved entity.
    pub unobserved_relationships: u64,
    /// Points dropped (non-finite or unknown entity).
    pub dropped_points: u64,
}

/// Why the detector could not be set up.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InitError {
    /// A const parameter does not fit the task table.
    Capacity(CapacityError),
    /// The task table has no valid network layout (a generator bug).
    Layout,
}

impl core::fmt::Display for InitError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            InitError::Capacity(e) => write!(f, "detector type does not fit the task: {e}"),
            InitError::Layout => f.write_str("task table has no valid network layout"),
        }
    }
}

impl From<CapacityError> for InitError {
    fn from(e: CapacityError) -> Self {
        InitError::Capacity(e)
    }
}

/// State that is not plain numbers (written explicitly by [`Detector::init`]).
#[derive(Debug)]
struct State<const R: usize> {
    task: &'static TaskTable,
    rnd_layout: RndLayout,
    aux_layout: AuxLayout,
    gate_mode: GateMode,
    theta_imp: f32,
    loaded: bool,
    /// Bumped by every bundle load and level change (worker encoders copy the model when it moved).
    model_version: u64,
    last_seq: Option<u64>,
    streaks: [Streak; R],
    evidence: [Evidence; R],
    /// The detector's streak under `detection.combine = "sum"`.
    summed_streak: Streak,
    /// The highest progress of the episode's evaluated ticks (`detection.monotone_progress`).
    progress_high: f32,
    /// The last evaluated tick's own progress, before `monotone_progress` holds it.
    tick_progress: f32,
    /// The episode's progress regression (`detection.progress_regression`).
    regression: ProgressRegression,
    /// Its threshold from the bundle (`Some` exactly when the spec turns the rule on).
    progress_threshold: Option<f32>,
    latch: Latch,
    report: TickReport<R>,
    episode: EpisodeStats,
}

/// The detector of one task. Const parameters: `E` entities, `R` relationships, `N`
/// observation points, `P` points per pair cloud, `K` kNN neighbours, `WMAX` widest EdgeConv
/// layer, `CAT` concatenated EdgeConv width, `S` shared width, `L` latent size, `ENC` encoder
/// parameters, `RND` parameters of one relationship's RND, `AUX` estimator parameters. Use the
/// generated alias (`rafail::<task>::Detector`) rather than spelling them.
#[derive(Debug)]
pub struct Detector<
    const E: usize,
    const R: usize,
    const N: usize,
    const P: usize,
    const K: usize,
    const WMAX: usize,
    const CAT: usize,
    const S: usize,
    const L: usize,
    const ENC: usize,
    const RND: usize,
    const AUX: usize,
> {
    // Plain numbers (valid when all-zero):
    encoder: Encoder<P, K, WMAX, CAT, S, L, ENC>,
    rnd: [[f32; RND]; R],
    aux: [f32; AUX],
    thresholds: [f32; R],
    scene: Scene<N, E, P>,
    rnd_scratch: RndScratch,
    aux_scratch: AuxScratch,
    // References, options and enums, written by `init`:
    state: State<R>,
}

impl<
    const E: usize,
    const R: usize,
    const N: usize,
    const P: usize,
    const K: usize,
    const WMAX: usize,
    const CAT: usize,
    const S: usize,
    const L: usize,
    const ENC: usize,
    const RND: usize,
    const AUX: usize,
> Detector<E, R, N, P, K, WMAX, CAT, S, L, ENC, RND, AUX>
{
    fn layouts(task: &TaskTable) -> Result<(EncoderLayout, RndLayout, AuxLayout), InitError> {
        let b = &task.budget;
        let encoder = EncoderLayout::new(b.encoder_widths, b.shared_width, b.latent_dim)
            .ok_or(InitError::Layout)?;
        let rnd = RndLayout::new(
            b.latent_dim,
            &Widths::new(b.rnd_widths).ok_or(InitError::Layout)?,
            b.rnd_output_dim,
            b.film_width,
        );
        let aux = AuxLayout::new(
            task.entities.len(),
            task.relationships.len(),
            &Widths::new(b.aux_widths).ok_or(InitError::Layout)?,
        );
        Ok((encoder, rnd, aux))
    }

    /// Checks that the const parameters hold `task`.
    pub fn check(task: &TaskTable) -> Result<(), InitError> {
        let (encoder, rnd, aux) = Self::layouts(task)?;
        let b = &task.budget;
        layout::exactly("ENTITIES", task.entities.len(), E)?;
        layout::exactly("RELATIONSHIPS", task.relationships.len(), R)?;
        layout::at_least("OBSERVATION_POINTS", b.observation_points, N)?;
        layout::at_least(
            "OBSERVATION_POINTS (u16 indices)",
            N,
            usize::from(u16::MAX) + 1,
        )?;
        layout::exactly("POINTS_PER_PAIR", b.points_per_pair(), P)?;
        layout::exactly("RND_PARAMS", rnd.total, RND)?;
        layout::exactly("AUX_PARAMS", aux.total, AUX)?;
        Encoder::<P, K, WMAX, CAT, S, L, ENC>::check(&encoder, b.knn_k)?;
        Ok(())
    }

    /// Initialises a detector for `task` in place (no model loaded yet), without a temporary on
    /// the stack; see the module docs for where to put the slot.
    pub fn init<'s>(
        slot: &'s mut MaybeUninit<Self>,
        task: &'static TaskTable,
    ) -> Result<&'s mut Self, InitError> {
        Self::check(task)?;
        let (encoder, rnd_layout, aux_layout) = Self::layouts(task)?;
        let ptr = slot.as_mut_ptr();
        // SAFETY: `ptr` is valid for writes of one `Self`. Every field except `state` is plain
        // numbers (floats, integers, `repr(u8)` enums with a zero variant, arrays and structs
        // of those), for which all-zero bytes are a valid value; `state` is then written as a
        // whole before any reference to `Self` exists.
        unsafe {
            ptr.write_bytes(0, 1);
            core::ptr::addr_of_mut!((*ptr).state).write(State {
                task,
                rnd_layout,
                aux_layout,
                gate_mode: task.detection.gate_mode,
                theta_imp: task.detection.theta_imp,
                loaded: false,
                model_version: 0,
                last_seq: None,
                streaks: [Streak::default(); R],
                evidence: [Evidence::default(); R],
                summed_streak: Streak::default(),
                progress_high: 0.0,
                tick_progress: 0.0,
                regression: ProgressRegression::default(),
                progress_threshold: None,
                latch: Latch::default(),
                report: TickReport::default(),
                episode: EpisodeStats::default(),
            });
        }
        // SAFETY: every field is initialised (above).
        let detector = unsafe { slot.assume_init_mut() };
        detector.encoder.configure(encoder, task.budget.knn_k)?;
        detector.encoder.set_simd_level(SimdLevel::detect());
        Ok(detector)
    }

    /// A heap-allocated detector for `task` (no model loaded yet): one allocation.
    #[cfg(feature = "std")]
    pub fn boxed(task: &'static TaskTable) -> Result<std::boxed::Box<Self>, InitError> {
        let mut slot = std::boxed::Box::<Self>::new_uninit();
        Self::init(&mut slot, task)?;
        // SAFETY: `init` succeeded, so the slot is initialised.
        Ok(unsafe { slot.assume_init() })
    }

    /// The compiled task.
    pub fn task(&self) -> &'static TaskTable {
        self.state.task
    }

    /// Whether a model bundle is loaded.
    pub fn is_loaded(&self) -> bool {
        self.state.loaded
    }

    /// The instruction set of the encoder's hot loops (detected at init).
    pub fn simd_level(&self) -> SimdLevel {
        self.encoder.simd_level()
    }

    /// Forces an instruction set; `false` (no change) when this CPU lacks it.
    pub fn set_simd_level(&mut self, level: SimdLevel) -> bool {
        self.state.model_version += 1;
        self.encoder.set_simd_level(level)
    }

    /// Loads a model bundle (see [`crate::bundle`] for the checks) into the detector's storage.
    /// No allocation. On `Err` the detector has no model (ticks report
    /// [`TickStatus::NoModel`]) until a bundle loads.
    pub fn load(&mut self, bytes: &[u8]) -> Result<(), BundleError> {
        self.state.loaded = false;
        self.state.model_version += 1;
        self.load_payload(bundle::payload(bytes)?)?;
        self.state.loaded = true;
        Ok(())
    }

    /// Loads an owned bundle (`std`; encodes it once, then [`Detector::load`]).
    #[cfg(feature = "std")]
    pub fn load_bundle(&mut self, bundle: &bundle::Bundle) -> Result<(), BundleError> {
        self.load(&bundle.to_bytes())
    }

    fn load_payload(&mut self, payload: &[u8]) -> Result<(), BundleError> {
        let task = self.state.task;
        let b = &task.budget;
        let mut r = Reader::new(payload);
        let name: &str = r.take("task")?;
        if name != task.name {
            return Err(BundleError::WrongTask {
                expected: task.name,
                found: Name::new(name),
            });
        }
        let hash: u64 = r.take("spec hash")?;
        if hash != task.spec_hash {
            return Err(BundleError::SpecHash {
                expected: task.spec_hash,
                found: hash,
            });
        }
        let scalar = |r: &mut Reader<'_>, shape: Shape, expected: usize| {
            let found: u32 = r.take("shapes")?;
            if found as usize != expected {
                return Err(BundleError::Shape {
                    shape,
                    expected: expected as u64,
                    found: u64::from(found),
                });
            }
            Ok(())
        };
        let list = |r: &mut Reader<'_>, count: Shape, item: fn(u8) -> Shape, expected: &[usize]| {
            let n = r.len("shapes")?;
            if n != expected.len() {
                return Err(BundleError::Shape {
                    shape: count,
                    expected: expected.len() as u64,
                    found: n as u64,
                });
            }
            for (i, &want) in expected.iter().enumerate() {
                let found: u32 = r.take("shapes")?;
                if found as usize != want {
                    return Err(BundleError::Shape {
                        shape: item(i as u8),
                        expected: want as u64,
                        found: u64::from(found),
                    });
                }
            }
            Ok(())
        };
        scalar(&mut r, Shape::Entities, task.entities.len())?;
        scalar(&mut r, Shape::Relationships, task.relationships.len())?;
        scalar(&mut r, Shape::PointsPerPair, b.points_per_pair())?;
        scalar(&mut r, Shape::KnnK, b.knn_k)?;
        list(
            &mut r,
            Shape::EncoderLayers,
            Shape::EncoderWidth,
            b.encoder_widths,
        )?;
        scalar(&mut r, Shape::SharedWidth, b.shared_width)?;
        scalar(&mut r, Shape::LatentDim, b.latent_dim)?;
        list(&mut r, Shape::RndLayers, Shape::RndWidth, b.rnd_widths)?;
        scalar(&mut r, Shape::RndOutputDim, b.rnd_output_dim)?;
        scalar(&mut r, Shape::FilmWidth, b.film_width)?;
        list(&mut r, Shape::AuxLayers, Shape::AuxWidth, b.aux_widths)?;

        let code: u8 = r.take("gate mode")?;
        let theta_imp: f32 = r.take("theta imp")?;
        if !(theta_imp > 0.0 && theta_imp < 1.0) {
            return Err(BundleError::BadValue {
                section: Section::ThetaImp,
                index: 0,
            });
        }
        if bundle::gate_mode_from_code(code) != Some(task.detection.gate_mode)
            || theta_imp != task.detection.theta_imp
        {
            return Err(BundleError::DetectionMismatch);
        }

        let count = |r: &mut Reader<'_>, shape: Shape, expected: usize| {
            let n = r.len(shape.name())?;
            if n != expected {
                return Err(BundleError::Shape {
                    shape,
                    expected: expected as u64,
                    found: n as u64,
                });
            }
            Ok(())
        };
        count(&mut r, Shape::Thresholds, R)?;
        let thresholds = &mut self.thresholds;
        r.floats(
            R,
            |k, v| {
                if !(v.is_finite() && v > 0.0) {
                    return Err(crate::plan::ValueDefect::NotPositive);
                }
                thresholds[k] = v;
                Ok(())
            },
            Section::Thresholds,
        )?;

        let progress_threshold: Option<f32> = r.take("progress threshold")?;
        match progress_threshold {
            Some(v) if !(v.is_finite() && v > 0.0) => {
                // The value after the R relationship thresholds.
                return Err(BundleError::BadValue {
                    section: Section::Thresholds,
                    index: R as u32,
                });
            }
            _ if progress_threshold.is_some() != task.detection.progress_regression => {
                return Err(BundleError::DetectionMismatch);
            }
            _ => {}
        }

        let encoder_plan = Plan::encoder(self.encoder.layout());
        count(&mut r, Shape::EncoderParams, encoder_plan.len())?;
        stream(
            &mut r,
            &encoder_plan,
            self.encoder.storage_mut(),
            Section::Encoder,
        )?;

        count(&mut r, Shape::RndBlocks, R)?;
        let rnd_plan = Plan::rnd(&self.state.rnd_layout);
        for (k, storage) in self.rnd.iter_mut().enumerate() {
            count(&mut r, Shape::RndParams(k as u8), rnd_plan.len())?;
            stream(&mut r, &rnd_plan, storage, Section::Rnd(k as u8))?;
        }

        let aux_plan = Plan::aux(&self.state.aux_layout);
        count(&mut r, Shape::AuxParams, aux_plan.len())?;
        stream(&mut r, &aux_plan, &mut self.aux, Section::Estimator)?;

        // The calibration record documents the thresholds; the detector does not need it.
        let _alpha: f32 = r.take("calibration")?;
        let _achieved_alpha: f32 = r.take("calibration")?;
        let _episodes: u32 = r.take("calibration")?;
        let _method: u8 = r.take("calibration")?;
        let _data_hash: u64 = r.take("calibration")?;

        if r.remaining() != 0 {
            return Err(BundleError::TrailingBytes {
                count: r.remaining() as u64,
            });
        }
        self.state.gate_mode = task.detection.gate_mode;
        self.state.theta_imp = theta_imp;
        self.state.progress_threshold = progress_threshold;
        Ok(())
    }

    /// Starts a new episode: clears the latched alarm, the last sequence number, the report and
    /// the episode counters. The model stays loaded.
    pub fn reset(&mut self) {
        self.state.latch.reset();
        self.state.streaks = [Streak::default(); R];
        self.state.evidence = [Evidence::default(); R];
        self.state.summed_streak = Streak::default();
        self.state.progress_high = 0.0;
        self.state.tick_progress = 0.0;
        self.state.regression = ProgressRegression::default();
        self.state.last_seq = None;
        self.state.report = TickReport::default();
        self.state.episode = EpisodeStats::default();
    }

    /// The latest report.
    pub fn report(&self) -> &TickReport<R> {
        &self.state.report
    }

    /// The last evaluated tick's own progress (the policy's or the estimator's, clamped into
    /// `[0, 1]`): the report's progress, except under `detection.monotone_progress`, where the
    /// report holds the episode's highest so far. The progress regression reads this one, so a
    /// cup that falls is scored at the stage the episode reached while its fall still counts.
    pub fn tick_progress(&self) -> f32 {
        self.state.tick_progress
    }

    /// The episode's latched alarm.
    pub fn alarm(&self) -> Option<crate::report::Alarm> {
        self.state.latch.alarm()
    }

    /// Episode counters.
    pub fn episode_stats(&self) -> &EpisodeStats {
        &self.state.episode
    }

    /// Evaluates one tick: `observation` is the newest one (or none this period), `slot` the
    /// scheduler slot. Timing fields stay zero except the release time (a
    /// [`Runner`](crate::schedule::Runner) fills them). Never panics on bad input; see
    /// [`crate::observation`] for how bad values are treated.
    pub fn evaluate(
        &mut self,
        observation: Option<&Observation<N, R>>,
        slot: Slot,
    ) -> &TickReport<R> {
        self.tick(observation, slot, None::<&mut NativeOnly>, None)
    }

    /// [`Detector::evaluate`] with the tick's network calls (encoder, RND scores, estimator)
    /// made by `networks` instead of the engine's kernels; the loaded bundle still supplies
    /// the thresholds and detection settings, and everything else is the engine's (see
    /// [`crate::networks`]). A failed call ends the tick as [`TickStatus::InferenceFailed`].
    pub fn evaluate_with<X: Networks + ?Sized>(
        &mut self,
        observation: Option<&Observation<N, R>>,
        slot: Slot,
        networks: &mut X,
    ) -> &TickReport<R> {
        self.tick(observation, slot, Some(networks), None)
    }

    /// Starts a pool of `threads` threads (this one included) that [`Detector::evaluate_parallel`]
    /// shares each tick's relationships with: `threads - 1` workers, each with its own copy of
    /// the encoder (`size_of` the encoder each). With `pin`, this thread is pinned to `pin[0]`
    /// and worker `w` to `pin[w]`. The only allocations and thread creations are here.
    #[cfg(feature = "std")]
    pub fn start_workers(
        &self,
        threads: usize,
        pin: Option<&[usize]>,
    ) -> Result<Workers<Encoder<P, K, WMAX, CAT, S, L, ENC>>, WorkersError> {
        if let Some(&core) = pin.and_then(|cores| cores.first())
            && !crate::workers::pin_current_thread(core)
        {
            return Err(WorkersError::Pin(core));
        }
        let (layout, knn_k) = (*self.encoder.layout(), self.state.task.budget.knn_k);
        Workers::start(threads, pin, self.state.model_version, || {
            let mut encoder = Encoder::boxed(layout, knn_k).ok()?;
            encoder.copy_model_from(&self.encoder);
            Some(encoder)
        })
    }

    /// [`Detector::evaluate`] with the observed relationships' encoder and RND work shared
    /// among `workers` (from [`Detector::start_workers`]); reports bit-identical to
    /// [`Detector::evaluate`]. No allocation, no thread creation. After a bundle load or a level
    /// change the workers' encoders are brought up to date first (a copy of the weights).
    #[cfg(feature = "std")]
    pub fn evaluate_parallel(
        &mut self,
        observation: Option<&Observation<N, R>>,
        slot: Slot,
        workers: &mut Workers<Encoder<P, K, WMAX, CAT, S, L, ENC>>,
    ) -> &TickReport<R> {
        let main = &self.encoder;
        workers.sync(self.state.model_version, |encoder| {
            encoder.copy_model_from(main);
        });
        self.tick(observation, slot, None::<&mut NativeOnly>, Some(workers))
    }

    fn tick<X: Networks + ?Sized>(
        &mut self,
        observation: Option<&Observation<N, R>>,
        slot: Slot,
        mut external: Option<&mut X>,
        fanout: Option<&mut dyn Fanout<Encoder<P, K, WMAX, CAT, S, L, ENC>>>,
    ) -> &TickReport<R> {
        let alarm = self.state.latch.alarm();
        let report = &mut self.state.report;
        *report = TickReport {
            tick: slot.tick,
            seq: self.state.last_seq.unwrap_or(0),
            alarm,
            timing: TickTiming {
                release_ns: slot.release_ns,
                ..TickTiming::default()
            },
            ..TickReport::default()
        };
        for (rel, &threshold) in report.relationships.iter_mut().zip(&self.thresholds) {
            rel.threshold = threshold;
        }
        self.state.episode.ticks += 1;
        if !self.state.loaded {
            report.status = TickStatus::NoModel;
            return &self.state.report;
        }
        let observation = match observation {
            Some(o) if self.state.last_seq.is_none_or(|last| o.seq > last) => o,
            other => {
                report.status = TickStatus::Stale;
                if let Some(o) = other {
                    report.seq = o.seq;
                }
                self.state.episode.stale += 1;
                return &self.state.report;
            }
        };
        self.state.last_seq = Some(observation.seq);
        report.seq = observation.seq;
        report.status = TickStatus::Evaluated;
        self.state.episode.evaluated += 1;

        let task = self.state.task;
        let mut input = InputReport::default();
        self.scene.ingest(
            &observation.points,
            task.budget.min_points_per_entity,
            &mut input,
        );
        self.state.episode.dropped_points += u64::from(input.non_finite + input.unknown_entity);

        // Importance and progress: the policy's, the estimator filling what is missing.
        let mut importance = [0.0_f32; R];
        let mut need_estimator = false;
        match &observation.importance {
            Some(policy) => {
                for (out, &v) in importance.iter_mut().zip(policy) {
                    if v.is_finite() {
                        let clamped = v.clamp(0.0, 1.0);
                        input.importance_clamped += u8::from(clamped != v);
                        *out = clamped;
                    } else {
                        input.importance_rejected += 1;
                        *out = f32::NAN;
                        need_estimator = true;
                    }
                }
            }
            None => need_estimator = true,
        }
        let mut progress = match observation.progress {
            Some(v) if v.is_finite() => {
                let clamped = v.clamp(0.0, 1.0);
                input.progress_clamped = clamped != v;
                Some(clamped)
            }
            Some(_) => {
                input.progress_rejected = true;
                None
            }
            None => None,
        };
        need_estimator |= progress.is_none();
        report.importance_source = match (&observation.importance, input.importance_rejected) {
            (None, _) => Source::Estimator,
            (Some(_), 0) => Source::Policy,
            (Some(_), _) => Source::Mixed,
        };
        report.progress_source = if progress.is_some() {
            Source::Policy
        } else {
            Source::Estimator
        };
        if need_estimator {
            let mut summaries = [crate::pair::EntitySummary::default(); E];
            for (e, s) in summaries.iter_mut().enumerate() {
                *s = *self.scene.summary(e);
            }
            let (estimate, rejected) = match external.as_deref_mut() {
                None => estimator::estimate(
                    &self.state.aux_layout,
                    &self.aux,
                    &summaries,
                    task.budget.observation_points,
                    &observation.ee_pose,
                    observation.gripper,
                    &mut self.aux_scratch,
                ),
                Some(networks) => {
                    let d = self.state.aux_layout.inputs;
                    let mut features = [0.0_f32; MAX_AUX_INPUTS];
                    let rejected = estimator::features(
                        &summaries,
                        task.budget.observation_points,
                        &observation.ee_pose,
                        observation.gripper,
                        &mut features[..d],
                    );
                    let mut out = [0.0_f32; MAX_RELATIONSHIPS + 1];
                    if networks
                        .estimate(&features[..d], &mut out[..R + 1])
                        .is_err()
                    {
                        return self.inference_failed(input);
                    }
                    let mut estimate = estimator::Estimate {
                        importance: [0.0; MAX_RELATIONSHIPS],
                        progress: out[R],
                    };
                    estimate.importance[..R].copy_from_slice(&out[..R]);
                    (estimate, rejected)
                }
            };
            input.state_rejected = rejected;
            for (out, &v) in importance.iter_mut().zip(&estimate.importance) {
                if observation.importance.is_none() || out.is_nan() {
                    *out = v;
                }
            }
            progress = progress.or(Some(estimate.progress));
        }
        let tick_progress = progress.unwrap_or(0.0);
        let mut progress = tick_progress;
        if task.detection.monotone_progress {
            // Kept in `progress_high` only once the tick is scored, like the streaks.
            progress = self.state.progress_high.max(progress);
        }
        report.progress = progress;

        // Scores of the observed relationships first (on worker threads when given), then the
        // decisions in spec order: a failed external call leaves every streak and average as
        // it was.
        let mut observed = [false; R];
        for (k, rel) in task.relationships.iter().enumerate() {
            observed[k] =
                self.scene.observed(usize::from(rel.a)) && self.scene.observed(usize::from(rel.b));
        }
        let mut scores = [0.0_f32; R];
        let scored = match external {
            None => {
                self.native_scores(&observed, progress, fanout, &mut scores);
                true
            }
            Some(networks) => self.external_scores(&observed, progress, networks, &mut scores),
        };
        if !scored {
            return self.inference_failed(input);
        }
        self.state.progress_high = progress;
        self.state.tick_progress = tick_progress;
        let report = &mut self.state.report;
        let evidence_ticks = task.detection.evidence_ticks;
        let rule = decision::RelationshipRule {
            mode: self.state.gate_mode,
            theta_imp: self.state.theta_imp,
            evidence_ticks,
        };
        let persistence = task.detection.persistence_ticks;
        let mut shares = [0.0_f32; R];
        for k in 0..R {
            let out: &mut RelationshipReport = &mut report.relationships[k];
            out.importance = importance[k];
            if !observed[k] {
                input.unobserved_relationships += 1;
                self.state.streaks[k].update(false, persistence);
                self.state.evidence[k].update(0.0, evidence_ticks);
                continue;
            }
            out.observed = true;
            out.score = scores[k];
            let tick = decision::rule_tick(
                rule,
                out.importance,
                out.score,
                out.threshold,
                &mut self.state.evidence[k],
            );
            out.fired = self.state.streaks[k].update(tick.held, persistence);
            out.ratio = tick.ratio;
            shares[k] = tick.share;
        }
        // The tick's own progress, as calibration reads it from the records: under
        // `monotone_progress` the held one never falls.
        let regression = self.state.progress_threshold.map(|threshold| {
            (
                self.state.regression.update(tick_progress, evidence_ticks),
                threshold,
            )
        });
        decision::fire_detector(
            &mut report.relationships,
            &shares,
            task.detection.combine,
            regression,
            &mut self.state.summed_streak,
            persistence,
        );
        self.state.episode.unobserved_relationships += u64::from(input.unobserved_relationships);
        report.input = input;
        report.fired = decision::attribute(&report.relationships);
        report.alarm = self.state.latch.update(
            slot.tick,
            observation.seq,
            report.fired,
            &report.relationships,
        );
        &self.state.report
    }

    /// The native scores of the observed relationships into `scores`, on `fanout`'s lanes when
    /// given (the `i`-th observed relationship on lane `i % lanes`), else on this thread.
    fn native_scores(
        &mut self,
        observed: &[bool; R],
        progress: f32,
        fanout: Option<&mut dyn Fanout<Encoder<P, K, WMAX, CAT, S, L, ENC>>>,
        scores: &mut [f32; R],
    ) {
        let mut items = [0_usize; R];
        let mut count = 0;
        for k in (0..R).filter(|&k| observed[k]) {
            items[count] = k;
            count += 1;
        }
        let results: [AtomicU32; R] = core::array::from_fn(|_| AtomicU32::new(0));
        let (scene, rnd, layout) = (&self.scene, &self.rnd, &self.state.rnd_layout);
        let task = self.state.task;
        let job = |encoder: &mut Encoder<P, K, WMAX, CAT, S, L, ENC>,
                   scratch: &mut RndScratch,
                   i: usize| {
            let k = items[i];
            scene.relationship_cloud(task, &task.relationships[k], encoder.cloud_mut());
            let z = encoder.forward();
            let score = rnd::score(layout, &rnd[k], z, progress, scratch);
            results[k].store(score.to_bits(), Ordering::Relaxed);
        };
        match fanout {
            Some(lanes) => lanes.run(&mut self.encoder, &mut self.rnd_scratch, count, &job),
            None => (0..count).for_each(|i| job(&mut self.encoder, &mut self.rnd_scratch, i)),
        }
        for k in items[..count].iter().copied() {
            scores[k] = f32::from_bits(results[k].load(Ordering::Relaxed));
        }
    }

    /// The scores of the observed relationships from an external backend, in spec order;
    /// `false` at the first failed call.
    fn external_scores<X: Networks + ?Sized>(
        &mut self,
        observed: &[bool; R],
        progress: f32,
        networks: &mut X,
        scores: &mut [f32; R],
    ) -> bool {
        for (k, rel) in self.state.task.relationships.iter().enumerate() {
            if !observed[k] {
                continue;
            }
            self.scene
                .relationship_cloud(self.state.task, rel, self.encoder.cloud_mut());
            let mut z = [0.0_f32; L];
            let latent = &mut z[..self.state.rnd_layout.latent];
            let score = networks
                .encode(self.encoder.cloud(), latent)
                .and_then(|()| networks.score(k, latent, progress));
            match score {
                Ok(score) => scores[k] = score,
                Err(_) => return false,
            }
        }
        true
    }

    /// Ends the current tick after a failed external network call: no decision, the latch kept.
    fn inference_failed(&mut self, input: InputReport) -> &TickReport<R> {
        let report = &mut self.state.report;
        report.status = TickStatus::InferenceFailed;
        report.input = input;
        for rel in &mut report.relationships {
            rel.fired = false;
            rel.ratio = 0.0;
        }
        report.fired = None;
        report.alarm = self.state.latch.alarm();
        &self.state.report
    }
}

/// Streams `plan`'s values from the reader into `storage`.
fn stream(
    r: &mut Reader<'_>,
    plan: &Plan,
    storage: &mut [f32],
    section: Section,
) -> Result<(), BundleError> {
    let mut base = 0;
    for segment in plan.segments() {
        let len = segment.len();
        r.floats(len, |k, v| segment.place(storage, k, v), section)
            .map_err(|e| match e {
                BundleError::BadValue { section, index } => BundleError::BadValue {
                    section,
                    index: base as u32 + index,
                },
                other => other,
            })?;
        base += len;
    }
    Ok(())
}

impl<
    const E: usize,
    const R: usize,
    const N: usize,
    const P: usize,
    const K: usize,
    const WMAX: usize,
    const CAT: usize,
    const S: usize,
    const L: usize,
    const ENC: usize,
    const RND: usize,
    const AUX: usize,
> Engine for Detector<E, R, N, P, K, WMAX, CAT, S, L, ENC, RND, AUX>
{
    type Input = Observation<N, R>;
    type Report = TickReport<R>;

    fn evaluate(&mut self, input: Option<&Self::Input>, slot: Slot) {
        Detector::evaluate(self, input, slot);
    }

    fn finish(&mut self, timing: TickTiming) -> &Self::Report {
        self.state.report.timing = timing;
        &self.state.report
    }
}
