//! Training one place: scene features from stored descriptors, the scenes the solve sees
//! ([`super::plan`]), LORS, template selection, model stored.

use crate::features::sequence_feature;
use crate::solve::{solve_lors_until, LorsError, LorsParams, LorsSolution};
use crate::store::{MergedScene, ModelRecord, SceneRecord, Store, StoreError};

use super::index::PlaceTemplates;
use super::plan::{plan_scenes, priority_order, Merged, SceneKey, ScenePolicy};

/// Asked between solver steps and scene reads; `true` abandons the place (cancel, shutdown).
/// `Sync` because the solve runs on a thread of the training pool.
pub type StopCheck<'a> = &'a (dyn Fn() -> bool + Sync);

/// Why a place could not be trained.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("scene feature: {0}")]
    Feature(#[from] crate::features::FeatureError),
    #[error("LORS: {0}")]
    Lors(crate::solve::LorsError),
    /// The stop check fired: nothing of the place was written.
    #[error("training cancelled")]
    Cancelled,
}

impl From<LorsError> for TrainError {
    fn from(e: LorsError) -> Self {
        match e {
            LorsError::Cancelled => TrainError::Cancelled,
            other => TrainError::Lors(other),
        }
    }
}

/// What a training run needs besides the data.
#[derive(Clone, Copy, Debug)]
pub struct TrainParams {
    pub lambda: f64,
    pub gamma: f64,
    pub max_iter: usize,
    pub frames_per_scene: usize,
    pub frame_len: usize,
    /// Which scenes a solve sees (near-duplicate merging and the cap).
    pub scenes: ScenePolicy,
}

/// Where one place's training time went (the job's profile sums them).
#[derive(Clone, Copy, Debug, Default)]
pub struct PlaceCost {
    /// Reading the place's records and its scenes' descriptors and forming their features (the
    /// scene plan included).
    pub read: std::time::Duration,
    /// The Gram and the LORS solve.
    pub solve: std::time::Duration,
    /// Writing the model (one store transaction).
    pub write: std::time::Duration,
}

/// Outcome of training one place.
pub enum Trained {
    /// Model stored; these are the kept templates.
    Model(Box<ModelRecord>, PlaceTemplates, PlaceCost),
    /// The place has no usable scene (or was deleted): it has no templates.
    Nothing,
}

/// The template feature of a scene: its frames padded cyclically (or cut) to `frames` frames, then
/// [`sequence_feature`]. Padding by repetition keeps a short scene's feature a valid unit vector whose
/// aligned cosine with a burst of its own frames is unchanged.
pub fn scene_feature(descriptors: &[Vec<f32>], frames: usize) -> Result<Vec<f32>, TrainError> {
    if descriptors.is_empty() {
        return Err(TrainError::Feature(
            crate::features::FeatureError::EmptySequence,
        ));
    }
    let padded: Vec<Vec<f32>> = (0..frames)
        .map(|i| descriptors[i % descriptors.len()].clone())
        .collect();
    Ok(sequence_feature(&padded)?)
}

/// Whether a stored scene was described with the configured descriptor (others were computed
/// with another configuration and are skipped, with a warning).
fn usable(scene: &SceneRecord, params: &TrainParams) -> bool {
    let ok = scene.descriptor_len as usize == params.frame_len;
    if !ok {
        tracing::warn!(
            scene = scene.id,
            descriptor_len = scene.descriptor_len,
            expected = params.frame_len,
            "skipping a scene described with another descriptor configuration"
        );
    }
    ok
}

/// Features of `scenes`, which must be usable (descriptors of the configured length; see
/// [`model_templates`], which filters them once).
fn scene_features(
    store: &Store,
    scenes: &[SceneRecord],
    params: &TrainParams,
) -> Result<Vec<(u64, Vec<f32>)>, TrainError> {
    let mut out = Vec::with_capacity(scenes.len());
    for scene in scenes {
        let descriptors = store.scene_descriptors(scene)?;
        out.push((
            scene.id,
            scene_feature(&descriptors, params.frames_per_scene)?,
        ));
    }
    Ok(out)
}

/// Kept scene indices for `gamma` from a stored model (no solve).
pub fn reselect(model: &ModelRecord, gamma: f64) -> Result<Vec<usize>, TrainError> {
    let solution = LorsSolution {
        w: Vec::new(),
        rho: model.rho.clone(),
        objective: Vec::new(),
        iterations: model.iterations,
        converged: model.converged,
        method: crate::solve::LorsMethod::default(),
        lambda: model.lambda,
        gram_row_sums: if model.gram_row_sums.len() == model.rho.len() {
            model.gram_row_sums.clone()
        } else {
            vec![1.0; model.rho.len()]
        },
    };
    Ok(solution.select_templates(gamma)?)
}

/// A solve over the scenes [`super::plan`] let in; every index is one into the scenes given.
pub struct Learned {
    /// W, rho, ... over `solved` (row k is scene `solved[k]`).
    pub solution: LorsSolution,
    pub solved: Vec<usize>,
    /// Kept templates, by rho descending.
    pub kept: Vec<usize>,
    pub merged: Vec<Merged>,
    pub over_cap: Vec<usize>,
}

/// LORS over a place's scene features (offered to the solve in the given order) and the templates
/// kept at `params.gamma`: the learning part of [`train_place`], also what `placerec eval`'s
/// `service` row runs.
pub fn learn_templates(
    features: &[(u64, Vec<f32>)],
    params: &TrainParams,
    pool: &rayon::ThreadPool,
    stop: StopCheck<'_>,
) -> Result<Learned, TrainError> {
    let order: Vec<usize> = (0..features.len()).collect();
    let plan = plan_scenes(&order, &params.scenes, |i| {
        Ok::<_, TrainError>(features[i].1.clone())
    })?;
    learn_planned(&plan, params, pool, stop)
}

fn learn_planned(
    plan: &super::plan::ScenePlan,
    params: &TrainParams,
    pool: &rayon::ThreadPool,
    stop: StopCheck<'_>,
) -> Result<Learned, TrainError> {
    let lors = LorsParams {
        lambda: params.lambda,
        max_iter: params.max_iter,
        ..LorsParams::default()
    };
    let solution = pool.install(|| {
        let columns: Vec<&[f32]> = plan.solved.iter().map(|(_, f)| f.as_slice()).collect();
        solve_lors_until(&columns, &lors, stop)
    })?;
    let solved: Vec<usize> = plan.solved.iter().map(|(i, _)| *i).collect();
    let kept = solution
        .select_templates(params.gamma)?
        .into_iter()
        .filter_map(|k| solved.get(k).copied())
        .collect();
    Ok(Learned {
        solution,
        solved,
        kept,
        merged: plan.merged.clone(),
        over_cap: plan.over_cap.clone(),
    })
}

/// Trains `place` and stores its model; `pool` bounds the CPU the solve may use.
///
/// With `job` set, the place is also recorded as finished in that job's progress, in the same transaction
/// as its model, and nothing is flushed: the caller flushes (many places at once). Without, the model is
/// durable on return. A failed place (an `Err` other than a store error) is recorded by neither; a
/// place abandoned because `stop` fired ([`TrainError::Cancelled`]) writes nothing at all.
///
/// Cost: the scene records are read once; descriptors, the Gram and the solve only for the scenes
/// [`super::plan`] lets in (at most `params.scenes.max_scenes`), so a place with thousands of
/// near-identical scenes costs about what one with `max_scenes` distinct ones does.
pub fn train_place(
    store: &Store,
    place: u64,
    params: &TrainParams,
    pool: &rayon::ThreadPool,
    job: Option<u64>,
    stop: StopCheck<'_>,
) -> Result<Trained, TrainError> {
    let started = std::time::Instant::now();
    // Read the generation before the scenes: an upload after this point keeps the place dirty.
    let generation = store.dirty_generation(place)?;
    if store.get_place(place)?.is_none() {
        record_nothing(store, job, place)?;
        return Ok(Trained::Nothing);
    }
    let scenes: Vec<SceneRecord> = store
        .scenes_of(place)?
        .into_iter()
        .filter(|s| usable(s, params))
        .collect();
    if scenes.is_empty() {
        match job {
            Some(job) => store.remove_model_in_job(job, place, generation)?,
            None => store.remove_model(place, generation)?,
        }
        return Ok(Trained::Nothing);
    }
    let keys: Vec<SceneKey<'_>> = scenes
        .iter()
        .map(|s| SceneKey {
            condition: &s.condition,
            captured_at: s.captured_at.as_deref(),
            created_at_ms: s.created_at_ms,
            id: s.id,
        })
        .collect();
    let order = priority_order(&keys);
    let plan = plan_scenes(&order, &params.scenes, |i| {
        if stop() {
            return Err(TrainError::Cancelled);
        }
        let descriptors = store.scene_descriptors(&scenes[i])?;
        scene_feature(&descriptors, params.frames_per_scene)
    })?;
    let read = started.elapsed();
    let learned = learn_planned(&plan, params, pool, stop)?;
    let solve = started.elapsed().saturating_sub(read);
    let train_ms = u64::try_from(started.elapsed().as_millis()).unwrap_or(u64::MAX);
    let id = |i: usize| scenes[i].id;
    // `solved` is ascending, so a kept scene's row is found by binary search.
    let row_of = |i: usize| learned.solved.binary_search(&i).ok();
    let kept_rows: Vec<usize> = learned.kept.iter().filter_map(|&i| row_of(i)).collect();
    let kept_features: Vec<&(usize, Vec<f32>)> = kept_rows
        .iter()
        .filter_map(|&k| plan.solved.get(k))
        .collect();
    let templates = PlaceTemplates {
        templates: kept_features
            .iter()
            .map(|(i, feature)| (id(*i), feature.clone()))
            .collect(),
        conditions: kept_features
            .iter()
            .map(|(i, _)| scenes[*i].condition.clone())
            .collect(),
    };
    let model = ModelRecord {
        place,
        scene_ids: learned.solved.iter().map(|&i| id(i)).collect(),
        w: learned.solution.w,
        rho: learned.solution.rho,
        kept: kept_rows,
        lambda: params.lambda,
        gamma: params.gamma,
        gram_row_sums: learned.solution.gram_row_sums,
        objective: learned.solution.objective,
        iterations: learned.solution.iterations,
        converged: learned.solution.converged,
        trained_at_ms: crate::store::now_ms(),
        train_ms,
        merged: learned
            .merged
            .iter()
            .map(|m| MergedScene {
                scene: id(m.scene),
                into: id(m.into),
            })
            .collect(),
        over_cap: learned.over_cap.iter().map(|&i| id(i)).collect(),
    };
    let writing = std::time::Instant::now();
    let stored = match job {
        Some(job) => store.put_model_in_job(job, &model, generation),
        None => store.put_model(&model, generation),
    };
    let cost = PlaceCost {
        read,
        solve,
        write: writing.elapsed(),
    };
    match stored {
        Ok(()) => Ok(Trained::Model(Box::new(model), templates, cost)),
        // Deleted while training: nothing to publish.
        Err(StoreError::NotFound { .. }) => {
            record_nothing(store, job, place)?;
            Ok(Trained::Nothing)
        }
        Err(e) => Err(e.into()),
    }
}

/// Records a place of `job` that had nothing to train (it no longer exists).
fn record_nothing(store: &Store, job: Option<u64>, place: u64) -> Result<(), StoreError> {
    match job {
        Some(job) => store.record_job_place(job, place, None),
        None => Ok(()),
    }
}

/// The kept templates of a stored model, recomputed from the stored descriptors, with their
/// scenes' conditions.
pub fn model_templates(
    store: &Store,
    model: &ModelRecord,
    params: &TrainParams,
) -> Result<PlaceTemplates, TrainError> {
    let mut scenes = Vec::new();
    for scene_id in model.kept_scene_ids() {
        if let Some(scene) = store.get_scene(model.place, scene_id)? {
            scenes.push(scene);
        }
    }
    scenes.retain(|s| usable(s, params));
    let templates = scene_features(store, &scenes, params)?;
    Ok(PlaceTemplates {
        templates,
        conditions: scenes.into_iter().map(|s| s.condition).collect(),
    })
}
