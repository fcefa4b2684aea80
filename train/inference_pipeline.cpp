#include "train/inference_pipeline.h"

#include <chrono>
#include <condition_variable>
#include <deque>
#include <exception>
#include <mutex>
#include <optional>
#include <thread>
#include <vector>

namespace clg {

namespace {

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point t0) { return std::chrono::duration<double>(Clock::now() - t0).count(); }

// A queue of at most `capacity` items between two stages. close() ends it:
// pop() then drains what is left and returns nothing; push() after close
// drops the item and returns false (a later stage failed, nobody will read
// it).
class StageQueue {
 public:
  explicit StageQueue(size_t capacity) : capacity_(capacity) {}

  bool push(InferItem item) {
    std::unique_lock<std::mutex> lock(mu_);
    room_.wait(lock, [&] { return closed_ || items_.size() < capacity_; });
    if (closed_) return false;
    items_.push_back(std::move(item));
    ready_.notify_one();
    return true;
  }

  std::optional<InferItem> pop() {
    std::unique_lock<std::mutex> lock(mu_);
    ready_.wait(lock, [&] { return closed_ || !items_.empty(); });
    if (items_.empty()) return std::nullopt;
    InferItem item = std::move(items_.front());
    items_.pop_front();
    room_.notify_one();
    return item;
  }

  void close() {
    std::lock_guard<std::mutex> lock(mu_);
    closed_ = true;
    ready_.notify_all();
    room_.notify_all();
  }

  // Closes and forgets what waits: a stage failed.
  void abandon() {
    std::lock_guard<std::mutex> lock(mu_);
    closed_ = true;
    items_.clear();
    ready_.notify_all();
    room_.notify_all();
  }

 private:
  size_t capacity_;
  std::mutex mu_;
  std::condition_variable ready_, room_;
  std::deque<InferItem> items_;
  bool closed_ = false;
};

// The reading stage's work for one item: false at the end of the stream.
bool read_item(Predictor& model, const std::function<bool(InferItem&)>& read, InferItem& item, InferStats& st) {
  const auto t = Clock::now();
  if (!read(item)) return false;
  item.input = model.input_of(item.rgb);
  st.read_seconds += seconds_since(t);
  return true;
}

// One run of the network over `items` (up to the model's batch).
void predict(Predictor& model, std::vector<InferItem>& items, InferStats& st) {
  std::vector<const std::vector<float>*> inputs;
  for (const auto& it : items) inputs.push_back(&it.input);
  const auto t = Clock::now();
  std::vector<Predictor::Depth> preds = model.depth_of_inputs(inputs);
  st.network_seconds += seconds_since(t);
  for (size_t i = 0; i < items.size(); ++i) {
    items[i].pred = std::move(preds[i]);
    items[i].input = {};
  }
}

InferStats run_serially(Predictor& model, const std::function<bool(InferItem&)>& read,
                        const std::function<void(InferItem&)>& write) {
  InferStats st;
  const auto t0 = Clock::now();
  for (bool more = true; more;) {
    std::vector<InferItem> batch;
    while (batch.size() < static_cast<size_t>(model.batch())) {
      InferItem item;
      if (!(more = read_item(model, read, item, st))) break;
      batch.push_back(std::move(item));
    }
    if (batch.empty()) break;
    predict(model, batch, st);
    for (auto& item : batch) {
      const auto t = Clock::now();
      write(item);
      st.write_seconds += seconds_since(t);
      ++st.images;
    }
  }
  st.seconds = seconds_since(t0);
  return st;
}

}  // namespace

InferStats run_depth_pipeline(Predictor& model, const std::function<bool(InferItem&)>& read,
                              const std::function<void(InferItem&)>& write, bool overlap, size_t queue_depth) {
  if (!overlap) return run_serially(model, read, write);
  InferStats st;
  // Room for a whole batch either side of the network, so that the reader
  // fills the next batch while the network runs this one.
  const size_t depth = std::max<size_t>(std::max<size_t>(1, queue_depth), static_cast<size_t>(model.batch()));
  StageQueue to_network(depth), to_writer(depth);
  std::exception_ptr read_error, write_error;
  const auto t0 = Clock::now();
  std::thread reader([&] {
    try {
      for (;;) {
        InferItem item;
        if (!read_item(model, read, item, st) || !to_network.push(std::move(item))) break;
      }
    } catch (...) {
      read_error = std::current_exception();
    }
    to_network.close();
  });
  std::thread writer([&] {
    try {
      while (auto item = to_writer.pop()) {
        auto t = Clock::now();
        write(*item);
        st.write_seconds += seconds_since(t);
        ++st.images;
      }
    } catch (...) {
      write_error = std::current_exception();
      to_writer.abandon();
      to_network.abandon();  // the reader stops at its next push
    }
  });
  std::exception_ptr network_error;
  try {
    // A batch waits for batch() items, or the end of the stream.
    for (bool more = true; more;) {
      std::vector<InferItem> batch;
      while (batch.size() < static_cast<size_t>(model.batch())) {
        auto item = to_network.pop();
        if (!(more = item.has_value())) break;
        batch.push_back(std::move(*item));
      }
      if (batch.empty()) break;
      predict(model, batch, st);
      for (auto& item : batch)
        if (!to_writer.push(std::move(item))) more = false;
    }
  } catch (...) {
    network_error = std::current_exception();
    to_network.abandon();
  }
  to_writer.close();
  reader.join();
  writer.join();
  st.seconds = seconds_since(t0);
  for (const auto& e : {read_error, network_error, write_error})
    if (e) std::rethrow_exception(e);
  return st;
}

}  // namespace clg
