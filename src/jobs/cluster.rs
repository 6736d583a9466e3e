//! Several nodes on one PostgreSQL database: how a node follows the models other nodes train,
//! and how it holds the job it runs.
//!
//! Following: every change to what queries are answered from bumps the database's map version
//! and notifies (see `migrations/postgres/0002_nodes.sql`). A node re-reads what changed since the
//! version it loaded when notified, and at least every [`ClusterConfig::follow_poll`] in case a
//! notification was missed (a dropped connection, a restart of PostgreSQL), so a committed change
//! reaches every node's index within `follow_poll` plus one refresh (plus up to
//! [`PUBLISH_BUILD_FACTOR`] index builds for a change of models while another node's job keeps
//! changing them: rebuilds are paced like that job's own publishing; a new calibration or setting
//! on the same templates is applied at once, without a rebuild).
//!
//! Jobs: a node claims a job under a lease of [`ClusterConfig::lease`] and a heartbeat extends it
//! every third of that (at most every second, which is also how soon a cancel asked on another
//! node is seen). A node that dies stops extending it; once it runs out another node claims the
//! job and resumes it from its recorded progress. A node that finds its lease lost (it was cut off
//! from the database for longer than the lease) stops the job without writing to it.

use std::sync::atomic::AtomicBool;

use super::*;
use crate::store::Projection;

/// The shortest gap between two rounds of following (a job notifies with every model it writes).
const FOLLOW_GAP: Duration = Duration::from_millis(200);

/// Timing of the multi-node protocol (`storage.*` settings).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ClusterConfig {
    /// How long a claimed job stays this node's without a heartbeat.
    pub lease: Duration,
    /// The longest a node goes without checking the map version.
    pub follow_poll: Duration,
}

impl Default for ClusterConfig {
    fn default() -> Self {
        ClusterConfig {
            lease: Duration::from_secs(15),
            follow_poll: Duration::from_secs(1),
        }
    }
}

impl ClusterConfig {
    /// How often the lease is extended (and a remote cancel noticed).
    pub fn heartbeat(&self) -> Duration {
        (self.lease / 3).clamp(Duration::from_millis(50), Duration::from_secs(1))
    }

    /// How often an idle worker looks for a job another node queued.
    pub fn claim_poll(&self) -> Duration {
        self.follow_poll.min(Duration::from_millis(500))
    }
}

/// What a node knows of the map version.
#[derive(Debug, Default)]
pub(super) struct FollowState {
    /// The version the published index holds every change up to.
    loaded: AtomicU64,
    /// The newest version seen in the database.
    observed: AtomicU64,
    /// The first check after start has loaded everything committed before it.
    caught_up: AtomicBool,
    /// Refreshes that changed something.
    refreshes: AtomicU64,
}

impl FollowState {
    pub(super) fn starting_at(version: Option<u64>) -> Self {
        let state = FollowState::default();
        match version {
            Some(v) => {
                state.loaded.store(v, Ordering::Relaxed);
                state.observed.store(v, Ordering::Relaxed);
            }
            // One node: nothing to follow.
            None => state.caught_up.store(true, Ordering::Relaxed),
        }
        state
    }
}

/// What one round of following did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Round {
    /// Nothing new for this node (or only its own writes).
    Current,
    /// New settings or calibration, on the same templates.
    Republished,
    /// Other nodes' models loaded and the index rebuilt.
    Rebuilt,
    /// A rebuild was due but not yet allowed; nothing was changed.
    Deferred,
}

/// How far a node has followed the map, for `/readyz` and `/metrics`.
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct FollowStatus {
    /// This node's name (`None` on sled).
    pub node: Option<String>,
    /// The map version the index holds (0 on sled).
    pub loaded_version: u64,
    /// The newest map version this node has seen.
    pub observed_version: u64,
    /// Whether the node has loaded everything committed before its first check.
    pub caught_up: bool,
    /// Refreshes that loaded another node's change.
    pub refreshes: u64,
}

/// Whether `stored` (read back from the database) is what this node holds: compared in the
/// node's own types, so that a float's trip through JSON text does not count as a change.
fn same<T: Serialize + ?Sized>(stored: &T, held: &T) -> bool {
    serde_json::to_value(stored).ok() == serde_json::to_value(held).ok()
}

impl Engine {
    /// How far this node has followed the map.
    pub fn follow_status(&self) -> FollowStatus {
        FollowStatus {
            node: self.store.node().map(str::to_owned),
            loaded_version: self.follow.loaded.load(Ordering::Relaxed),
            observed_version: self.follow.observed.load(Ordering::Relaxed),
            caught_up: self.follow.caught_up.load(Ordering::Relaxed),
            refreshes: self.follow.refreshes.load(Ordering::Relaxed),
        }
    }

    /// Follows the map until shutdown: waits for a notification (or `follow_poll`), then loads
    /// what other nodes changed. A lost listening connection is opened again at the next round.
    pub(super) fn follow_loop(self: Arc<Self>) {
        let poll = self.config.cluster.follow_poll;
        let mut listener: Option<MapListener> = None;
        // While another node's job keeps changing the map, index rebuilds are paced like that
        // job's own publishing: after one, the next waits a few times its duration, so following
        // takes at most about a fifth of this node's cores however fast the changes come. What
        // needs no rebuild (the calibration a job stores at its end, settings) is applied at once.
        let mut rebuild_after = Instant::now();
        loop {
            if self.is_shutting_down() {
                return;
            }
            let started = Instant::now();
            match self.follow_once(Instant::now() >= rebuild_after) {
                Ok(Round::Rebuilt) => {
                    rebuild_after = Instant::now() + self.last_build_time() * PUBLISH_BUILD_FACTOR;
                }
                Ok(Round::Deferred) => {
                    self.sleep_unless_shutdown(
                        rebuild_after.saturating_duration_since(Instant::now()),
                    );
                    continue;
                }
                Ok(Round::Current | Round::Republished) => {}
                Err(e) => tracing::warn!(error = %e, "cannot follow the map; trying again"),
            }
            // Notifications come with every write of a job: one round at most every FOLLOW_GAP.
            self.sleep_unless_shutdown(FOLLOW_GAP.saturating_sub(started.elapsed()));
            if listener.is_none() {
                listener = self.store.listen_map().unwrap_or_else(|e| {
                    tracing::debug!(error = %e, "cannot listen for map changes");
                    None
                });
            }
            match listener.as_mut().map(|l| l.wait(poll)) {
                Some(Ok(_)) => {}
                Some(Err(e)) => {
                    tracing::debug!(error = %e, "map listener lost");
                    listener = None;
                    self.sleep_unless_shutdown(poll);
                }
                None => self.sleep_unless_shutdown(poll),
            }
        }
    }

    fn sleep_unless_shutdown(&self, wait: Duration) {
        let queue = lock(&self.queue);
        if !queue.shutdown {
            drop(self.wake.wait_timeout(queue, wait));
        }
    }

    /// Loads every change other nodes committed since the loaded version: the settings, fusion
    /// and FOMP weights and the calibration as stored, the models they wrote, the places whose
    /// models are gone; then republishes the index. A round that would rebuild the index while
    /// `rebuild_allowed` is false changes nothing and says so ([`Round::Deferred`]).
    pub(super) fn follow_once(&self, rebuild_allowed: bool) -> Result<Round, EngineError> {
        let Some(version) = self.store.map_version()? else {
            return Ok(Round::Current);
        };
        self.follow.observed.fetch_max(version, Ordering::Relaxed);
        let since = self.follow.loaded.load(Ordering::Relaxed);
        if version <= since {
            self.follow.caught_up.store(true, Ordering::Relaxed);
            return Ok(Round::Current);
        }
        let started = Instant::now();
        // Listed before the store is read: a place is cached only after its model is stored, so
        // one cached now and missing from the snapshot below was deleted, whereas one cached
        // after the snapshot (by this node's own job) must not be taken for deleted.
        let cached = self.cache.place_ids();
        let (models, trained) = self.store.models_written_since(since)?;
        let trained: HashSet<u64> = trained.into_iter().collect();
        let gone: Vec<u64> = cached
            .into_iter()
            .filter(|place| !trained.contains(place))
            .collect();
        let settings: FusionSettings = self.store.meta_json(FUSION_KEY)?.unwrap_or_default();
        let learned: Option<LearnedWeights> = self.store.meta_json(LEARNED_FUSION_KEY)?;
        let fusion_changed = {
            let fusion = read_lock(&self.fusion);
            !same(&settings, &fusion.settings) || !same(&learned, &fusion.learned)
        };
        let rebuild = !models.is_empty() || !gone.is_empty() || fusion_changed;
        if rebuild && !rebuild_allowed {
            return Ok(Round::Deferred);
        }
        let mut republish = false;
        let runtime: Option<RuntimeSettings> = self.store.meta_json(RUNTIME_KEY)?;
        if let Some(stored) = runtime {
            let held = self.runtime();
            if !same(&stored, &held) {
                let rerank_changed = held.rerank != stored.rerank;
                *write_lock(&self.runtime) = stored;
                if rerank_changed {
                    self.load_rerank()?;
                    republish = true;
                }
            }
        }
        if fusion_changed {
            let mut fusion = write_lock(&self.fusion);
            fusion.settings = settings;
            fusion.learned = learned;
            fusion.learn_error = None;
        }
        let fomp_settings: FompSettings = self
            .store
            .meta_json(panorama::FOMP_SETTINGS_KEY)?
            .unwrap_or_default();
        let fomp_learned: Option<StoredLearnedFomp> =
            self.store.meta_json(panorama::LEARNED_FOMP_KEY)?;
        let fomp_changed = {
            let mut fomp = write_lock(&self.fomp);
            let differs =
                !same(&fomp_settings, &fomp.settings) || !same(&fomp_learned, &fomp.learned);
            if differs {
                fomp.settings = fomp_settings;
                fomp.learned = fomp_learned;
                fomp.learn_error = None;
            }
            differs
        };
        let calibration: Option<MapCalibration> =
            self.store.meta_json(CALIBRATION_KEY).unwrap_or(None);
        if calibration.is_some()
            && !same(
                &calibration.as_ref(),
                &self.calibration_snapshot().as_deref(),
            )
        {
            *write_lock(&self.calibration) = calibration.map(Arc::new);
            republish = true;
        }
        let loaded_at = Instant::now();
        let mut panoramas = fomp_changed;
        if rebuild {
            // New fusion weights: every cached template is fused anew from the stored models.
            let refused = self.refuse_cache()?;
            if !refused {
                let params = self.train_params(None);
                for model in &models {
                    let templates = train::model_templates(&self.store, model, &params)?;
                    self.set_templates(model.place, templates);
                }
            }
            for &place in &gone {
                self.cache.remove(place);
            }
            if !models.is_empty() || !gone.is_empty() {
                self.load_rerank()?;
            }
            // Rebuilding the panorama index reads every place's scenes: only when it can change.
            panoramas |= self.panorama_snapshot().is_some();
            for model in &models {
                if panoramas {
                    break;
                }
                panoramas = self
                    .store
                    .scenes_of(model.place)?
                    .iter()
                    .any(|scene| scene.projection == Projection::Equirectangular);
            }
        }
        if panoramas {
            self.refresh_panorama(false)?;
        }
        let built_at = Instant::now();
        if rebuild {
            self.rebuild(Build::Measured)?;
            self.note_locations_changed();
        } else if republish {
            // The same templates with the calibration (or second stage) now stored: a copy of
            // the published index, not a rebuild.
            let index = (*self.snapshot())
                .clone()
                .with_calibration(self.calibration_snapshot())
                .with_rerank(read_lock(&self.rerank).clone());
            self.index.publish(index);
        }
        if rebuild || republish || panoramas {
            self.follow.refreshes.fetch_add(1, Ordering::Relaxed);
            tracing::info!(
                from = since,
                to = version,
                models = models.len(),
                removed = gone.len(),
                rebuilt = rebuild,
                panorama = panoramas,
                load_ms = loaded_at.duration_since(started).as_millis(),
                build_ms = built_at.elapsed().as_millis(),
                "followed the map"
            );
        }
        self.follow.loaded.fetch_max(version, Ordering::Relaxed);
        self.follow.caught_up.store(true, Ordering::Relaxed);
        Ok(if rebuild {
            Round::Rebuilt
        } else if republish || panoramas {
            Round::Republished
        } else {
            Round::Current
        })
    }

    /// Extends the lease of the job this node runs until shutdown, noting a cancel asked on
    /// another node and a lease lost.
    pub(super) fn heartbeat_loop(self: Arc<Self>) {
        let cluster = self.config.cluster;
        loop {
            if self.is_shutting_down() {
                return;
            }
            let running = *lock(&self.running);
            if let Some(id) = running {
                match self.store.renew_lease(id, cluster.lease) {
                    Ok(Some(cancel)) => {
                        if cancel {
                            lock(&self.cancel).insert(id);
                        }
                    }
                    Ok(None) => {
                        tracing::warn!(
                            job = id,
                            "lost the job's lease; leaving it to its new holder"
                        );
                        lock(&self.lost_leases).insert(id);
                    }
                    Err(e) => tracing::warn!(job = id, error = %e, "cannot extend the job's lease"),
                }
            }
            self.sleep_unless_shutdown(cluster.heartbeat());
        }
    }

    /// Whether another node holds job `id` now (this node's lease ran out meanwhile).
    pub(super) fn lease_lost(&self, id: u64) -> bool {
        lock(&self.lost_leases).contains(&id)
    }

    /// The next job this node should run, claimed from the database; waits (up to
    /// `claim_poll` at a time, or until a job is queued here) while there is none. `None` at
    /// shutdown.
    pub(super) fn next_claimed_job(&self) -> Option<u64> {
        loop {
            if self.is_shutting_down() {
                return None;
            }
            match self.store.claim_job(self.config.cluster.lease) {
                Ok(Some(id)) => {
                    *lock(&self.running) = Some(id);
                    return Some(id);
                }
                Ok(None) => {}
                Err(e) => tracing::debug!(error = %e, "cannot claim a job"),
            }
            self.sleep_unless_shutdown(self.config.cluster.claim_poll());
        }
    }
}
