// ns per tensor for each eigen-solver, CPU float and double, on a batch of random DTI-like
// tensors (the GPU probe's tensors per second join with the GLSL port).
// Run: build/tests/numerics_bench
#include <benchmark/benchmark.h>

#include <random>
#include <vector>

#include <glm/gtc/quaternion.hpp>

#include "raycast/tensor_solvers.hpp"

namespace {

template <class T>
const std::vector<tc::Tensor6<T>>& batch() {
    static const std::vector<tc::Tensor6<T>> tensors = [] {
        std::mt19937 rng(3);
        std::normal_distribution<double> n(0.0, 1.0);
        std::uniform_real_distribution<double> u(0.1e-3, 1.8e-3);
        std::vector<tc::Tensor6<T>> out;
        for (int i = 0; i < 4096; ++i) {
            const glm::dmat3 r =
                glm::mat3_cast(glm::normalize(glm::dquat(n(rng), n(rng), n(rng), n(rng))));
            const glm::dvec3 l{u(rng), u(rng), u(rng)};
            const glm::dmat3 d =
                r * glm::dmat3(l.x, 0, 0, 0, l.y, 0, 0, 0, l.z) * glm::transpose(r);
            out.push_back({T(d[0][0]), T(d[1][0]), T(d[2][0]), T(d[1][1]), T(d[2][1]), T(d[2][2])});
        }
        return out;
    }();
    return tensors;
}

template <class T, class Solve>
void run(benchmark::State& state, Solve solve) {
    const auto& b = batch<T>();
    for (auto _ : state) {
        for (const auto& t : b) {
            auto r = solve(t);
            benchmark::DoNotOptimize(r);
        }
    }
    state.SetItemsProcessed(static_cast<int64_t>(state.iterations()) *
                            static_cast<int64_t>(b.size()));
}

void BM_RobustFloat(benchmark::State& s) {
    run<float>(s, [](const auto& t) { return tc::eigen_robust(t); });
}
void BM_RobustDouble(benchmark::State& s) {
    run<double>(s, [](const auto& t) { return tc::eigen_robust(t); });
}
void BM_HasanFloat(benchmark::State& s) {
    run<float>(s, [](const auto& t) { return tc::eigen_hasan(t); });
}
void BM_HasanDouble(benchmark::State& s) {
    run<double>(s, [](const auto& t) { return tc::eigen_hasan(t); });
}
void BM_JacobiDouble(benchmark::State& s) {
    run<double>(s, [](const auto& t) { return tc::eigen_jacobi(t); });
}
void BM_MajorEigenvectorFloat(benchmark::State& s) {
    run<float>(s, [](const auto& t) { return tc::major_eigenvector(t); });
}
BENCHMARK(BM_RobustFloat);
BENCHMARK(BM_MajorEigenvectorFloat);
BENCHMARK(BM_RobustDouble);
BENCHMARK(BM_HasanFloat);
BENCHMARK(BM_HasanDouble);
BENCHMARK(BM_JacobiDouble);

}  // namespace

BENCHMARK_MAIN();
