//! A value that may still be being computed on a thread of its own.
//!
//! CMA-ES at n ~ 1000 spends its time in three dense products: sampling the next generation
//! (y = B D z), the covariance update, and now and then an eigendecomposition. None of them is
//! needed the moment a generation's fitness arrives, so they run while workers evaluate, and the
//! step from "last result in" to "next candidates out" stays short.
//!
//! A [`Deferred`] computes exactly the function it was given, whether on its thread or, when no
//! thread could be had, by whoever asks first; so its value, and the run, never depend on timing.
//! It serialises as its value (waiting for it if need be) and clones cheaply (the value is shared).

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::sync::{Arc, Mutex, OnceLock, PoisonError};
use std::thread::JoinHandle;

type Work<T> = Box<dyn FnOnce() -> T + Send>;

pub struct Deferred<T>(Arc<Inner<T>>);

struct Inner<T> {
    value: OnceLock<T>,
    /// The computation, until someone (the thread, or a caller of `get`) takes it.
    work: Mutex<Option<Work<T>>>,
    thread: Mutex<Option<JoinHandle<()>>>,
}

impl<T: Send + Sync + 'static> Deferred<T> {
    /// A value that is already there.
    pub fn ready(value: T) -> Self {
        let inner = Inner {
            value: OnceLock::from(value),
            work: Mutex::new(None),
            thread: Mutex::new(None),
        };
        Deferred(Arc::new(inner))
    }

    /// `work()` on a new thread when `background`, else right away.
    pub fn spawn(background: bool, work: impl FnOnce() -> T + Send + 'static) -> Self {
        if !background {
            return Deferred::ready(work());
        }
        let inner = Arc::new(Inner {
            value: OnceLock::new(),
            work: Mutex::new(Some(Box::new(work) as Work<T>)),
            thread: Mutex::new(None),
        });
        let shared = inner.clone();
        let spawned = std::thread::Builder::new()
            .name("cma-background".into())
            .spawn(move || shared.run_work());
        // Without a thread the work simply runs in the first get().
        if let Ok(handle) = spawned {
            *inner.thread.lock().unwrap_or_else(PoisonError::into_inner) = Some(handle);
        }
        Deferred(inner)
    }

    /// The value, waiting for (or doing) the computation if it is not finished.
    pub fn get(&self) -> &T {
        if let Some(v) = self.0.value.get() {
            return v;
        }
        self.0.run_work();
        let handle = self
            .0
            .thread
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take();
        if let Some(h) = handle
            && let Err(panic) = h.join()
        {
            std::panic::resume_unwind(panic);
        }
        self.0.value.wait()
    }

    /// The value, moved out when this is its only holder, else cloned.
    pub fn into_value(self) -> T
    where
        T: Clone,
    {
        self.get();
        match Arc::try_unwrap(self.0) {
            Ok(inner) => inner.value.into_inner().expect("computed by get()"),
            Err(shared) => shared.value.get().expect("computed by get()").clone(),
        }
    }
}

impl<T> Inner<T> {
    fn run_work(&self) {
        let work = self
            .work
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take();
        if let Some(work) = work {
            let _ = self.value.set(work());
        }
    }
}

impl<T> Clone for Deferred<T> {
    fn clone(&self) -> Self {
        Deferred(self.0.clone())
    }
}

impl<T: std::fmt::Debug + Send + Sync + 'static> std::fmt::Debug for Deferred<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.get().fmt(f)
    }
}

/// Equal when the values are (waiting for both).
impl<T: PartialEq + Send + Sync + 'static> PartialEq for Deferred<T> {
    fn eq(&self, other: &Self) -> bool {
        self.get() == other.get()
    }
}

impl<T: Serialize + Send + Sync + 'static> Serialize for Deferred<T> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.get().serialize(s)
    }
}

impl<'de, T: Deserialize<'de> + Send + Sync + 'static> Deserialize<'de> for Deferred<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        T::deserialize(d).map(Deferred::ready)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn background_and_inline_give_the_same_value_and_serialise_as_it() {
        let slow = Deferred::spawn(true, || {
            std::thread::sleep(Duration::from_millis(20));
            vec![1.5f64, 2.5]
        });
        let copy = slow.clone();
        assert_eq!(*slow.get(), vec![1.5, 2.5]);
        assert_eq!(slow, Deferred::spawn(false, || vec![1.5, 2.5]));
        let json = serde_json::to_string(&copy).unwrap();
        assert_eq!(json, "[1.5,2.5]");
        let back: Deferred<Vec<f64>> = serde_json::from_str(&json).unwrap();
        assert_eq!(back.into_value(), vec![1.5, 2.5]);
        assert_eq!(copy.into_value(), vec![1.5, 2.5]);
    }

    #[test]
    fn many_readers_see_one_computation() {
        let calls = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let c = calls.clone();
        let d = Deferred::spawn(true, move || {
            c.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            std::thread::sleep(Duration::from_millis(10));
            7u64
        });
        let readers: Vec<_> = (0..4)
            .map(|_| {
                let d = d.clone();
                std::thread::spawn(move || *d.get())
            })
            .collect();
        for r in readers {
            assert_eq!(r.join().unwrap(), 7);
        }
        assert_eq!(calls.load(std::sync::atomic::Ordering::SeqCst), 1);
    }
}
