//! Data parallelism over devices in one process (`--devices cuda:0,...,cuda:9`
//! or `cpu,cpu` for tests).
//!
//! A [`Replicated`] network holds one copy per device; copy 0 is the master
//! and owns the optimiser. One [`Replicated::step`]:
//!
//! 1. splits the batch by rows into one shard per device,
//! 2. on every device at once (one thread each) computes the shard's mean
//!    loss weighted by its share of the batch, and its gradients,
//! 3. sums the gradients into the master (so they equal the gradient of the
//!    whole batch's mean loss),
//! 4. clips and steps Adam once, on the master,
//! 5. copies the master's variables to every other replica.
//!
//! So replicas are identical after every step, and a step on R replicas is
//! the step on one, up to float summation order. Losses must be means over
//! rows, and anything computed over the whole batch (advantage
//! normalisation) must be computed before the split.

use std::collections::BTreeMap;

use tch::{Device, Tensor, nn};

use crate::optim::{Adam, AdamConfig};

/// Parses `cpu`, `cuda` or `cuda:N`, comma-separated.
pub fn parse_devices(list: &str) -> Result<Vec<Device>, String> {
    let devices = list
        .split(',')
        .map(|name| match name.trim() {
            "cpu" => Ok(Device::Cpu),
            "cuda" => Ok(Device::Cuda(0)),
            other => other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse::<usize>().ok())
                .map(Device::Cuda)
                .ok_or_else(|| format!("unknown device {other:?} in {list:?}: use cpu, cuda or cuda:N")),
        })
        .collect::<Result<Vec<_>, _>>()?;
    if devices.is_empty() {
        return Err("no device given".into());
    }
    for device in &devices {
        if let Device::Cuda(n) = device
            && *n >= tch::Cuda::device_count() as usize
        {
            return Err(format!(
                "cuda:{n} asked for but this libtorch sees {} CUDA device(s) (CUDA available: {})",
                tch::Cuda::device_count(),
                tch::Cuda::is_available()
            ));
        }
    }
    Ok(devices)
}

/// A batch whose rows can be split across devices.
pub trait Shard: Send {
    fn rows(&self) -> i64;
    /// Rows `start..start + len`, on `device`.
    fn shard(&self, start: i64, len: i64, device: Device) -> Self;
}

/// Implements [`Shard`] for a struct whose fields are all [B, ...] tensors,
/// with `select_rows(index)` and `shuffled_minibatches(size, shuffler)`.
#[macro_export]
macro_rules! shard_by_rows {
    ($batch:ident { $first:ident $(, $field:ident)* $(,)? }) => {
        impl $batch {
            /// A second handle on the same tensors.
            pub fn shallow_clone(&self) -> Self {
                Self { $first: self.$first.shallow_clone(), $($field: self.$field.shallow_clone(),)* }
            }

            pub fn select_rows(&self, index: &tch::Tensor) -> Self {
                Self {
                    $first: self.$first.index_select(0, index),
                    $($field: self.$field.index_select(0, index),)*
                }
            }

            /// One epoch's minibatches: every row once, shuffled, `size`
            /// rows each (the last may have fewer).
            pub fn shuffled_minibatches(&self, size: usize, shuffler: &mut $crate::shuffle::Shuffler) -> Vec<Self> {
                let rows = self.$first.size()[0];
                let order = shuffler.permutation(rows as usize, self.$first.device());
                let size = size.max(1) as i64;
                (0..rows)
                    .step_by(size as usize)
                    .map(|start| self.select_rows(&order.narrow(0, start, (rows - start).min(size))))
                    .collect()
            }
        }
        impl $crate::parallel::Shard for $batch {
            fn rows(&self) -> i64 {
                self.$first.size()[0]
            }
            fn shard(&self, start: i64, len: i64, device: tch::Device) -> Self {
                Self {
                    $first: self.$first.narrow(0, start, len).to_device(device),
                    $($field: self.$field.narrow(0, start, len).to_device(device),)*
                }
            }
        }
    };
}

struct Replica<M> {
    store: nn::VarStore,
    /// The store's variables by name (sorted: the same order on every replica).
    variables: BTreeMap<String, Tensor>,
    model: M,
}

/// One network on one or more devices, with its optimiser.
pub struct Replicated<M> {
    replicas: Vec<Replica<M>>,
    adam: Adam,
}

/// What one optimisation step did.
pub struct StepReport<S> {
    /// Each shard's diagnostics, with its share of the batch.
    pub shards: Vec<(f64, S)>,
    /// The batch's loss (share-weighted sum of the shards' mean losses).
    pub loss: f64,
    pub grad_norm: f64,
}

impl<M: Send> Replicated<M> {
    /// Builds the network on every device and makes the copies identical to
    /// the master's initialisation.
    pub fn new(devices: &[Device], adam: AdamConfig, build: impl Fn(&nn::Path) -> M) -> Self {
        assert!(!devices.is_empty());
        let mut replicas: Vec<Replica<M>> = devices
            .iter()
            .map(|&device| {
                let store = nn::VarStore::new(device);
                let model = build(&store.root());
                let variables = store.variables().into_iter().collect();
                Replica { store, variables, model }
            })
            .collect();
        let (master, others) = replicas.split_first_mut().unwrap();
        for replica in others {
            replica.store.copy(&master.store).expect("replicas are built alike");
        }
        let adam = Adam::new(adam, &replicas[0].variables);
        Self { replicas, adam }
    }

    pub fn model(&self) -> &M {
        &self.replicas[0].model
    }

    pub fn devices(&self) -> Vec<Device> {
        self.replicas.iter().map(|r| r.store.device()).collect()
    }

    /// The master's variables by name.
    pub fn variables(&self) -> &BTreeMap<String, Tensor> {
        &self.replicas[0].variables
    }

    pub fn optimiser(&self) -> &Adam {
        &self.adam
    }

    /// One step of the mean of `loss` over `batch`. `loss` gets a replica's
    /// model and its shard, and returns the shard's mean loss and any
    /// diagnostics.
    pub fn step<B, S>(&mut self, batch: &B, loss: impl Fn(&M, &B) -> (Tensor, S) + Sync) -> StepReport<S>
    where
        B: Shard,
        S: Send,
    {
        let rows = batch.rows();
        assert!(rows > 0, "an optimisation step needs samples");
        let replicas = self.replicas.len() as i64;
        let shards: Vec<(f64, B)> = (0..replicas)
            .filter_map(|r| {
                let (start, end) = (rows * r / replicas, rows * (r + 1) / replicas);
                let device = self.replicas[r as usize].store.device();
                (end > start).then(|| ((end - start) as f64 / rows as f64, batch.shard(start, end - start, device)))
            })
            .collect();
        for replica in &self.replicas {
            for variable in replica.variables.values() {
                variable.shallow_clone().zero_grad();
            }
        }
        let loss = &loss;
        let run = move |replica: &mut Replica<M>, (share, shard): (f64, B)| {
            let (value, diagnostics) = loss(&replica.model, &shard);
            (&value * share).backward();
            (share, value.double_value(&[]), diagnostics)
        };
        // The master's shard runs on the calling thread: libtorch's CPU
        // thread pool (OpenMP) belongs to the thread that uses it, and a
        // fresh thread per step would build a fresh pool every time.
        let mut shards = shards.into_iter();
        let (master, others) = self.replicas.split_first_mut().unwrap();
        let master_shard = shards.next().expect("the master always gets rows");
        let results: Vec<(f64, f64, S)> = std::thread::scope(|scope| {
            let handles: Vec<_> = others
                .iter_mut()
                .zip(shards)
                .map(|(replica, shard)| scope.spawn(move || run(replica, shard)))
                .collect();
            let mut results = vec![run(master, master_shard)];
            results.extend(handles.into_iter().map(|h| h.join().expect("a replica's step panicked")));
            results
        });
        let (master, others) = self.replicas.split_first_mut().unwrap();
        tch::no_grad(|| {
            for (name, variable) in &master.variables {
                let mut grad = variable.grad();
                for replica in others.iter() {
                    let theirs = replica.variables[name].grad();
                    if theirs.defined() {
                        // Every shard runs the whole network, so the master has a gradient too.
                        assert!(grad.defined(), "{name} has a gradient on a replica but not on the master");
                        let _ = grad.g_add_(&theirs.to_device(grad.device()));
                    }
                }
            }
        });
        let grad_norm = self.adam.step(&master.variables);
        self.sync_replicas();
        let loss = results.iter().map(|(share, value, _)| share * value).sum();
        StepReport { shards: results.into_iter().map(|(share, _, s)| (share, s)).collect(), loss, grad_norm }
    }

    /// Copies the master's variables to every other replica.
    fn sync_replicas(&mut self) {
        let (master, others) = self.replicas.split_first_mut().unwrap();
        tch::no_grad(|| {
            for replica in others {
                for (name, variable) in &replica.variables {
                    variable.shallow_clone().copy_(&master.variables[name]);
                }
            }
        });
    }

    /// Variables and optimiser moments as named tensors, for checkpoints.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> =
            self.variables().iter().map(|(name, v)| (format!("{prefix}{name}"), v.shallow_clone())).collect();
        out.extend(self.adam.state(&format!("{prefix}adam.")));
        out
    }

    /// Restores what [`Self::state`] saved, on every replica.
    pub fn load_state(
        &mut self,
        prefix: &str,
        adam_steps: u64,
        tensors: &BTreeMap<String, Tensor>,
    ) -> Result<(), String> {
        for (name, variable) in &self.replicas[0].variables {
            let key = format!("{prefix}{name}");
            let saved = tensors.get(&key).ok_or_else(|| format!("checkpoint lacks {key}"))?;
            if saved.size() != variable.size() {
                return Err(format!("{key}: shape {:?} in the checkpoint, {:?} here", saved.size(), variable.size()));
            }
            tch::no_grad(|| variable.shallow_clone().copy_(saved));
        }
        self.adam.load_state(&format!("{prefix}adam."), adam_steps, tensors)?;
        self.sync_replicas();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Kind, nn::Module};

    struct Batch {
        x: Tensor,
        y: Tensor,
    }
    crate::shard_by_rows!(Batch { x, y });

    fn mlp(path: &nn::Path) -> nn::Sequential {
        nn::seq().add(nn::linear(path / "a", 6, 16, Default::default())).add_fn(|x| x.tanh()).add(nn::linear(
            path / "b",
            16,
            1,
            Default::default(),
        ))
    }

    fn mse(model: &nn::Sequential, batch: &Batch) -> (Tensor, ()) {
        ((model.forward(&batch.x).squeeze_dim(-1) - &batch.y).square().mean(Kind::Float), ())
    }

    fn snapshot(replicated: &Replicated<nn::Sequential>) -> Vec<Vec<f32>> {
        replicated.variables().values().map(|v| Vec::try_from(&v.flatten(0, -1)).unwrap()).collect()
    }

    #[test]
    fn a_step_on_two_cpu_replicas_equals_the_step_on_one() {
        tch::manual_seed(11);
        let batch =
            Batch { x: Tensor::randn([37, 6], tch::kind::FLOAT_CPU), y: Tensor::randn([37], tch::kind::FLOAT_CPU) };
        let adam = AdamConfig { max_grad_norm: 0.3, ..AdamConfig::with_learning_rate(1e-2) };
        tch::manual_seed(5);
        let mut one = Replicated::new(&[Device::Cpu], adam, mlp);
        tch::manual_seed(5);
        let mut two = Replicated::new(&[Device::Cpu, Device::Cpu], adam, mlp);
        assert_eq!(snapshot(&one), snapshot(&two));
        let handle = batch.shallow_clone();
        assert_eq!((handle.x.data_ptr(), handle.y.data_ptr()), (batch.x.data_ptr(), batch.y.data_ptr()));
        let epoch = batch.shuffled_minibatches(16, &mut crate::shuffle::Shuffler::new(1));
        assert_eq!(epoch.iter().map(|b| b.rows()).collect::<Vec<_>>(), [16, 16, 5]);
        for _ in 0..3 {
            let (a, b) = (one.step(&batch, mse), two.step(&batch, mse));
            assert!((a.loss - b.loss).abs() < 1e-5 && (a.grad_norm - b.grad_norm).abs() < 1e-5);
            assert_eq!(b.shards.len(), 2);
        }
        for (x, y) in snapshot(&one).iter().flatten().zip(snapshot(&two).iter().flatten()) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
        // The second replica holds exactly the master's values.
        let replica: Vec<Vec<f32>> =
            two.replicas[1].variables.values().map(|v| Vec::try_from(&v.flatten(0, -1)).unwrap()).collect();
        assert_eq!(replica, snapshot(&two));
    }

    #[test]
    fn devices_parse_with_clear_errors() {
        assert_eq!(parse_devices("cpu,cpu").unwrap(), [Device::Cpu, Device::Cpu]);
        assert!(parse_devices("tpu").unwrap_err().contains("unknown device \"tpu\""));
        if !tch::Cuda::is_available() {
            assert!(parse_devices("cuda:3").unwrap_err().contains("CUDA device"));
        }
    }
}
