//! The in-memory template index and the per-place template cache it is built from.
//!
//! Readers take an `Arc` snapshot of the current [`TemplateIndex`] and keep it for the whole query; a
//! training job rebuilds the index from the cache and swaps the slot, so a query never waits on training
//! (the write lock is held only for the pointer swap). Large indexes also get the compact form of the
//! two-stage search ([`CompactPolicy`]), built here on the job thread so queries never pay for it.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, RwLock};

use crate::recognize::{CompactConfig, IndexBuilder, IndexError, TemplateIndex, TemplateMeta};

/// Default of [`CompactPolicy::min_templates`]. The exact scan streams every f32 row: 2,000
/// templates of 3 HOG frames (11,340 values) are 91 MB, about 4 ms at the ~21 GB/s the scan bench
/// measured on 2 cores, already a large share of a 150 queries/s budget; below that the exact scan
/// is cheap and the approximate first stage would only add risk.
pub const DEFAULT_COMPACT_MIN_TEMPLATES: usize = 2_000;

/// When a published index gets the compact form used by
/// [`TemplateIndex::recognize_two_stage`](crate::recognize::TemplateIndex::recognize_two_stage).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CompactPolicy {
    /// Build the compact form when the index holds at least this many templates (0: always,
    /// `usize::MAX`: never).
    pub min_templates: usize,
    /// How the compact form is built.
    pub config: CompactConfig,
}

impl Default for CompactPolicy {
    fn default() -> Self {
        CompactPolicy {
            min_templates: DEFAULT_COMPACT_MIN_TEMPLATES,
            config: CompactConfig::default(),
        }
    }
}

impl CompactPolicy {
    /// Whether an index of `templates` templates gets the compact form. An empty index never does
    /// (there is nothing to scan).
    pub fn applies_to(&self, templates: usize) -> bool {
        templates > 0 && templates >= self.min_templates
    }
}

/// One kept template: the scene id and its sequence feature.
pub type Template = (u64, Vec<f32>);

/// The published index snapshot.
pub struct IndexSlot {
    current: RwLock<Arc<TemplateIndex>>,
}

impl IndexSlot {
    /// An empty index of dimension `dim`.
    pub fn new(dim: usize) -> Self {
        Self {
            current: RwLock::new(Arc::new(TemplateIndex::empty(dim))),
        }
    }

    /// The current snapshot (cheap: one `Arc` clone).
    pub fn snapshot(&self) -> Arc<TemplateIndex> {
        match self.current.read() {
            Ok(guard) => Arc::clone(&guard),
            // A panic while swapping cannot leave a half-written Arc; the value is still valid.
            Err(poisoned) => Arc::clone(&poisoned.into_inner()),
        }
    }

    /// Replaces the snapshot.
    pub fn publish(&self, index: TemplateIndex) {
        let index = Arc::new(index);
        match self.current.write() {
            Ok(mut guard) => *guard = index,
            Err(poisoned) => *poisoned.into_inner() = index,
        }
    }
}

/// Kept templates per place: the source of every published index.
pub struct TemplateCache {
    dim: usize,
    /// Segment length of the compact form: one frame, so that bursts of 1..=f frames are
    /// shortlisted by their best alignment (`dim` would serve only full-length queries).
    frame_len: usize,
    places: Mutex<BTreeMap<u64, Vec<Template>>>,
    compact: RwLock<CompactPolicy>,
}

impl TemplateCache {
    /// An empty cache of `dim`-long templates with the default [`CompactPolicy`] and a compact
    /// form over whole rows.
    pub fn new(dim: usize) -> Self {
        Self::per_frame(dim, dim)
    }

    /// An empty cache of templates of `dim / frame_len` frames whose compact form has one row
    /// per frame (a `frame_len` that does not divide `dim` falls back to whole rows).
    pub fn per_frame(dim: usize, frame_len: usize) -> Self {
        let frame_len = if frame_len > 0 && dim % frame_len == 0 {
            frame_len
        } else {
            dim
        };
        Self {
            dim,
            frame_len,
            places: Mutex::new(BTreeMap::new()),
            compact: RwLock::new(CompactPolicy::default()),
        }
    }

    /// The policy applied by [`TemplateCache::build`].
    pub fn compact_policy(&self) -> CompactPolicy {
        match self.compact.read() {
            Ok(guard) => *guard,
            Err(poisoned) => *poisoned.into_inner(),
        }
    }

    /// Replaces the policy applied by the next [`TemplateCache::build`].
    pub fn set_compact_policy(&self, policy: CompactPolicy) {
        match self.compact.write() {
            Ok(mut guard) => *guard = policy,
            Err(poisoned) => *poisoned.into_inner() = policy,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<u64, Vec<Template>>> {
        match self.places.lock() {
            Ok(guard) => guard,
            Err(poisoned) => poisoned.into_inner(),
        }
    }

    /// Sets a place's templates (an empty list removes the place).
    pub fn set(&self, place: u64, templates: Vec<Template>) {
        let mut places = self.lock();
        if templates.is_empty() {
            places.remove(&place);
        } else {
            places.insert(place, templates);
        }
    }

    /// Removes a place.
    pub fn remove(&self, place: u64) {
        self.lock().remove(&place);
    }

    /// Total templates held.
    pub fn template_count(&self) -> usize {
        self.lock().values().map(Vec::len).sum()
    }

    /// Builds an index of every cached template, with the compact form when the
    /// [`CompactPolicy`] says so (without it, logged, if the compact configuration is invalid).
    pub fn build(&self) -> Result<TemplateIndex, IndexError> {
        let index = self.build_exact()?;
        let policy = self.compact_policy();
        if !policy.applies_to(index.len()) {
            return Ok(index);
        }
        match index.with_compact_frames(policy.config, self.frame_len) {
            Ok(index) => Ok(index),
            // A bad compact configuration must not stop training from publishing: queries fall
            // back to the exact scan, which is always correct.
            Err(e) => {
                tracing::warn!(error = %e, "compact index not built; using the exact scan");
                self.build_exact()
            }
        }
    }

    fn build_exact(&self) -> Result<TemplateIndex, IndexError> {
        let places = self.lock();
        let mut builder = IndexBuilder::new(self.dim);
        builder.reserve(places.values().map(Vec::len).sum());
        for (&place, templates) in places.iter() {
            for (scene, vector) in templates {
                builder.add(
                    TemplateMeta {
                        place,
                        template: *scene,
                    },
                    vector,
                )?;
            }
        }
        Ok(builder.build())
    }
}
