//! A module's tensors by their dotted path (`layer1.0.conv1.weight`), the names checkpoints and
//! messages use: burn's visitors and mappers see one tensor at a time, these keep the path.

use burn::module::{Flag, Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::Tensor;

/// Sees each float tensor (parameters and running statistics) and training flag with its path.
pub trait PathVisitor {
    /// A float tensor at `path`.
    fn float<const D: usize>(&mut self, path: &str, param: &Param<Tensor<D>>);

    /// A training flag at `path`.
    fn flag(&mut self, path: &str, flag: &Param<Flag>) {
        let _ = (path, flag);
    }
}

/// Replaces each float tensor and training flag, knowing its path.
pub trait PathMapper {
    /// The float tensor to put at `path` instead of `param`.
    fn float<const D: usize>(&mut self, path: &str, param: Param<Tensor<D>>) -> Param<Tensor<D>>;

    /// The flag to put at `path` instead of `flag`.
    fn flag(&mut self, path: &str, flag: Param<Flag>) -> Param<Flag> {
        let _ = path;
        flag
    }
}

/// Tracks the path while burn walks a module.
struct WithPath<V> {
    path: Vec<String>,
    inner: V,
}

impl<V> WithPath<V> {
    fn current(&self) -> String {
        self.path.join(".")
    }
}

impl<V: PathVisitor> ModuleVisitor for WithPath<V> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let path = self.current();
        self.inner.float(&path, param);
    }

    fn visit_flag(&mut self, flag: &Param<Flag>) {
        let path = self.current();
        self.inner.flag(&path, flag);
    }
}

impl<V: PathMapper> ModuleMapper for WithPath<V> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let path = self.current();
        self.inner.float(&path, param)
    }

    fn map_flag(&mut self, flag: Param<Flag>) -> Param<Flag> {
        let path = self.current();
        self.inner.flag(&path, flag)
    }
}

/// Walks `module` with `visitor`, which it returns.
pub fn visit<M: Module, V: PathVisitor>(module: &M, visitor: V) -> V {
    let mut walker = WithPath {
        path: vec![],
        inner: visitor,
    };
    module.visit(&mut walker);
    walker.inner
}

/// `module` with every tensor and flag replaced by `mapper`.
pub fn map<M: Module, V: PathMapper>(module: M, mapper: V) -> M {
    module.map(&mut WithPath {
        path: vec![],
        inner: mapper,
    })
}
