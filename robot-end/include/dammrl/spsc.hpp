// A bounded single-producer single-consumer ring: wait-free push and pop, no allocation after
// construction. The hand-over between the real-time servo tick and the link thread.
#pragma once

#include <atomic>
#include <cstddef>
#include <vector>

namespace dammrl {

template <typename T>
class SpscRing {
public:
    explicit SpscRing(size_t capacity) : buf_(capacity + 1) {}
    // Producer: false when full (nothing written).
    bool push(const T& v) {
        size_t h = head_.load(std::memory_order_relaxed);
        size_t n = next(h);
        if (n == tail_.load(std::memory_order_acquire)) return false;
        buf_[h] = v;
        head_.store(n, std::memory_order_release);
        return true;
    }
    // Consumer: the oldest element, or nullptr when empty (valid until pop).
    const T* front() const {
        size_t t = tail_.load(std::memory_order_relaxed);
        if (t == head_.load(std::memory_order_acquire)) return nullptr;
        return &buf_[t];
    }
    void pop() { tail_.store(next(tail_.load(std::memory_order_relaxed)), std::memory_order_release); }
    // Consumer: move the oldest element into out; false when empty.
    bool pop_into(T& out) {
        const T* v = front();
        if (!v) return false;
        out = *v;
        pop();
        return true;
    }
    // Consumer: drop everything (only while the producer is idle).
    void clear() { tail_.store(head_.load(std::memory_order_acquire), std::memory_order_release); }

private:
    size_t next(size_t i) const { return i + 1 == buf_.size() ? 0 : i + 1; }
    std::vector<T> buf_;
    alignas(64) std::atomic<size_t> head_{0};
    alignas(64) std::atomic<size_t> tail_{0};
};

}  // namespace dammrl
