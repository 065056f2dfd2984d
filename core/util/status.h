// Status helpers shared by the whole project. Errors cross library boundaries as absl::Status;
// LibTorch reports errors by throwing c10::Error (a std::exception), so core/ catches them at its
// edge with CallGuarded and returns a Status instead.
#pragma once

#include <exception>
#include <utility>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"

namespace depth {

// Runs fn() and turns an exception into an INTERNAL (or the given code) status whose message
// starts with `what`. fn returns void or absl::Status.
template <typename Fn>
absl::Status CallGuarded(absl::string_view what, Fn&& fn) {
  try {
    if constexpr (std::is_same_v<decltype(fn()), absl::Status>) {
      return fn();
    } else {
      fn();
      return absl::OkStatus();
    }
  } catch (const std::exception& e) {
    return absl::InternalError(absl::StrCat(what, ": ", e.what()));
  }
}

}  // namespace depth

#define DEPTH_STATUS_CONCAT_INNER_(a, b) a##b
#define DEPTH_STATUS_CONCAT_(a, b) DEPTH_STATUS_CONCAT_INNER_(a, b)

// Returns from the enclosing function if `expr` (an absl::Status) is not OK.
#define DEPTH_RETURN_IF_ERROR(expr)                \
  do {                                             \
    ::absl::Status _depth_status = (expr);         \
    if (!_depth_status.ok()) return _depth_status; \
  } while (0)

// `lhs = value of expr` (an absl::StatusOr<T>), or returns its error.
#define DEPTH_ASSIGN_OR_RETURN(lhs, expr) \
  DEPTH_ASSIGN_OR_RETURN_IMPL_(DEPTH_STATUS_CONCAT_(_depth_statusor_, __LINE__), lhs, expr)
#define DEPTH_ASSIGN_OR_RETURN_IMPL_(tmp, lhs, expr) \
  auto tmp = (expr);                                 \
  if (!tmp.ok()) return std::move(tmp).status();     \
  lhs = std::move(tmp).value()
