//! Walking and replacing a module's float parameters by their dotted paths.
//!
//! Everything manirep does to parameters outside a forward pass (the optimiser, EMA, gradient
//! statistics, checkpoints) goes through these three functions, with each parameter flattened to
//! one dimension. burn's visitor and mapper API changes between releases; this file is where
//! that change lands.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Gradients, Tensor, TensorData};

/// A float parameter (or its gradient) flattened to 1-D, detached from any autodiff graph.
#[derive(Clone, Debug)]
pub struct Named {
    /// Dotted module path, e.g. `unet.down.0.res1.block1.conv.weight`.
    pub path: String,
    /// The parameter's shape before flattening.
    pub shape: Vec<usize>,
    /// The flattened values.
    pub value: Tensor<1>,
}

struct Collect<'a> {
    path: Vec<String>,
    grads: Option<&'a Gradients>,
    out: Vec<Named>,
}

impl ModuleVisitor for Collect<'_> {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val();
        let tensor = match self.grads {
            None => Some(value.inner()),
            Some(grads) => value.grad(grads),
        };
        if let Some(t) = tensor {
            let shape = t.dims().to_vec();
            let n = shape.iter().product::<usize>();
            self.out.push(Named {
                path: self.path.join("."),
                shape,
                value: t.reshape([n]),
            });
        }
    }
}

/// Every float parameter of `module`, in visiting order (stable for a given module type).
pub fn collect<M: Module>(module: &M) -> Vec<Named> {
    let mut v = Collect {
        path: Vec::new(),
        grads: None,
        out: Vec::new(),
    };
    module.visit(&mut v);
    v.out
}

/// The gradient of every float parameter of `module` that received one.
pub fn collect_grads<M: Module>(module: &M, grads: &Gradients) -> Vec<Named> {
    let mut v = Collect {
        path: Vec::new(),
        grads: Some(grads),
        out: Vec::new(),
    };
    module.visit(&mut v);
    v.out
}

struct Draw;

impl ModuleVisitor for Draw {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        param.val();
    }
}

/// Give every float parameter of `module` its initial value now, in visiting order. burn draws
/// a new module's parameters lazily, at their first use; [`crate::backend::seeded_module`]
/// calls this so that the draws happen while it holds the random generator.
pub fn draw_initial_values<M: Module>(module: &M) {
    module.visit(&mut Draw);
}

struct Replace<F> {
    path: Vec<String>,
    f: F,
}

impl<F: FnMut(&str, Tensor<1>) -> Tensor<1>> ModuleMapper for Replace<F> {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let dims = tensor.dims();
        let n = dims.iter().product::<usize>();
        let autodiff = tensor.is_autodiff();
        let require_grad = tensor.is_require_grad();
        // The parameter's buffer moves into `f` without a second reference, so that a kernel
        // holding the only handle may update it in place (the optimiser and the EMA over the
        // paper model's 1 GB of weights would otherwise allocate and fault in 1 GB per step).
        let new = (self.f)(&self.path.join("."), tensor.inner().reshape([n]));
        assert_eq!(
            new.dims()[0],
            n,
            "replacement for {} has the wrong size",
            self.path.join(".")
        );
        let t: Tensor<D> = new.reshape(dims);
        let t = if autodiff { Tensor::from_inner(t) } else { t };
        let t = if require_grad { t.require_grad() } else { t };
        Param::from_mapped_value(id, t, mapper)
    }
}

/// Replace parameters: `f(path, current_flat_value)` returns the new flat value (the current
/// one to keep it). Autodiff association and `require_grad` are preserved.
pub fn replace<M: Module>(module: M, f: impl FnMut(&str, Tensor<1>) -> Tensor<1>) -> M {
    module.map(&mut Replace {
        path: Vec::new(),
        f,
    })
}

/// Host copy of a tensor's values, row-major.
pub fn to_vec<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.to_data()
        .convert::<f32>()
        .as_slice::<f32>()
        .expect("float tensor")
        .to_vec()
}

/// A flat tensor from host values.
pub fn from_vec(values: Vec<f32>, device: &burn::tensor::Device) -> Tensor<1> {
    let n = values.len();
    Tensor::from_data(TensorData::new(values, [n]), device)
}

/// Total number of float parameters.
pub fn count<M: Module>(module: &M) -> usize {
    module.num_params()
}
