// bpe_tokenizer.cpp: see bpe_tokenizer.hpp for the contract.
#include "anomnovic/runtime/bpe_tokenizer.hpp"

#include <unicode/uchar.h>
#include <unicode/unorm2.h>
#include <unicode/ustring.h>
#include <unicode/utypes.h>
#include <zlib.h>

#include <algorithm>
#include <array>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <mutex>
#include <system_error>

namespace anomnovic::runtime {

namespace {

// ------------------------------------------------------------------------------------------
// UTF-8 / UTF-16 / UTF-32 conversions.

// Decodes UTF-8; each maximal invalid subpart becomes one U+FFFD (Python errors="replace").
std::u32string utf8_to_u32(std::string_view s) {
  std::u32string out;
  out.reserve(s.size());
  const auto* p = reinterpret_cast<const unsigned char*>(s.data());
  const std::size_t n = s.size();
  std::size_t i = 0;
  while (i < n) {
    const unsigned c = p[i];
    if (c < 0x80) {
      out.push_back(c);
      ++i;
      continue;
    }
    int len = 0;
    unsigned lo = 0x80, hi = 0xBF;
    char32_t cp = 0;
    if (c >= 0xC2 && c <= 0xDF) {
      len = 2;
      cp = c & 0x1F;
    } else if (c >= 0xE0 && c <= 0xEF) {
      len = 3;
      cp = c & 0x0F;
      if (c == 0xE0) lo = 0xA0;
      if (c == 0xED) hi = 0x9F;
    } else if (c >= 0xF0 && c <= 0xF4) {
      len = 4;
      cp = c & 0x07;
      if (c == 0xF0) lo = 0x90;
      if (c == 0xF4) hi = 0x8F;
    } else {
      out.push_back(0xFFFD);
      ++i;
      continue;
    }
    std::size_t j = i + 1;
    bool ok = true;
    for (int k = 1; k < len; ++k, ++j) {
      const unsigned lo_k = (k == 1) ? lo : 0x80;
      const unsigned hi_k = (k == 1) ? hi : 0xBF;
      if (j >= n || p[j] < lo_k || p[j] > hi_k) {
        ok = false;
        break;
      }
      cp = (cp << 6) | (p[j] & 0x3F);
    }
    if (!ok) {
      out.push_back(0xFFFD);
      i = j;  // the maximal subpart consumed so far
      continue;
    }
    out.push_back(cp);
    i = j;
  }
  return out;
}

void append_utf8(std::string& out, char32_t c) {
  if (c < 0x80) {
    out.push_back(static_cast<char>(c));
  } else if (c < 0x800) {
    out.push_back(static_cast<char>(0xC0 | (c >> 6)));
    out.push_back(static_cast<char>(0x80 | (c & 0x3F)));
  } else if (c < 0x10000) {
    out.push_back(static_cast<char>(0xE0 | (c >> 12)));
    out.push_back(static_cast<char>(0x80 | ((c >> 6) & 0x3F)));
    out.push_back(static_cast<char>(0x80 | (c & 0x3F)));
  } else {
    out.push_back(static_cast<char>(0xF0 | (c >> 18)));
    out.push_back(static_cast<char>(0x80 | ((c >> 12) & 0x3F)));
    out.push_back(static_cast<char>(0x80 | ((c >> 6) & 0x3F)));
    out.push_back(static_cast<char>(0x80 | (c & 0x3F)));
  }
}

std::string u32_to_utf8(std::u32string_view s) {
  std::string out;
  out.reserve(s.size());
  for (char32_t c : s) append_utf8(out, c);
  return out;
}

std::u16string u32_to_u16(std::u32string_view s) {
  std::u16string out;
  out.reserve(s.size());
  for (char32_t c : s) {
    if (c >= 0x10000) {
      c -= 0x10000;
      out.push_back(static_cast<char16_t>(0xD800 + (c >> 10)));
      out.push_back(static_cast<char16_t>(0xDC00 + (c & 0x3FF)));
    } else {
      out.push_back(static_cast<char16_t>(c));
    }
  }
  return out;
}

std::u32string u16_to_u32(std::u16string_view s) {
  std::u32string out;
  out.reserve(s.size());
  for (std::size_t i = 0; i < s.size(); ++i) {
    const char32_t c = s[i];
    if (c >= 0xD800 && c < 0xDC00 && i + 1 < s.size() && s[i + 1] >= 0xDC00 && s[i + 1] < 0xE000) {
      out.push_back(0x10000 + ((c - 0xD800) << 10) + (s[i + 1] - 0xDC00));
      ++i;
    } else {
      out.push_back(c);
    }
  }
  return out;
}

// ------------------------------------------------------------------------------------------
// ICU wrappers (UTF-16 in/out). On an ICU failure the input is returned unchanged.

std::u32string icu_normalize(const UNormalizer2* norm, const std::u32string& s) {
  if (norm == nullptr) return s;
  const std::u16string src = u32_to_u16(s);
  std::u16string dst(src.size() * 3 + 16, u'\0');
  UErrorCode err = U_ZERO_ERROR;
  int32_t len = unorm2_normalize(
      norm, reinterpret_cast<const UChar*>(src.data()), static_cast<int32_t>(src.size()),
      reinterpret_cast<UChar*>(dst.data()), static_cast<int32_t>(dst.size()), &err);
  if (err == U_BUFFER_OVERFLOW_ERROR) {
    dst.assign(static_cast<std::size_t>(len) + 1, u'\0');
    err = U_ZERO_ERROR;
    len = unorm2_normalize(norm, reinterpret_cast<const UChar*>(src.data()),
                           static_cast<int32_t>(src.size()), reinterpret_cast<UChar*>(dst.data()),
                           static_cast<int32_t>(dst.size()), &err);
  }
  if (U_FAILURE(err)) return s;
  dst.resize(static_cast<std::size_t>(len));
  return u16_to_u32(dst);
}

const UNormalizer2* nfc() {
  UErrorCode err = U_ZERO_ERROR;
  const UNormalizer2* n = unorm2_getNFCInstance(&err);
  return U_FAILURE(err) ? nullptr : n;
}

const UNormalizer2* nfkc() {
  UErrorCode err = U_ZERO_ERROR;
  const UNormalizer2* n = unorm2_getNFKCInstance(&err);
  return U_FAILURE(err) ? nullptr : n;
}

std::u32string icu_lower(const std::u32string& s) {
  bool ascii = true;
  for (char32_t c : s) ascii = ascii && c < 0x80;
  if (ascii) {
    std::u32string out = s;
    for (char32_t& c : out)
      if (c >= 'A' && c <= 'Z') c += 32;
    return out;
  }
  const std::u16string src = u32_to_u16(s);
  std::u16string dst(src.size() * 2 + 16, u'\0');
  UErrorCode err = U_ZERO_ERROR;
  int32_t len = u_strToLower(reinterpret_cast<UChar*>(dst.data()), static_cast<int32_t>(dst.size()),
                             reinterpret_cast<const UChar*>(src.data()),
                             static_cast<int32_t>(src.size()), "", &err);
  if (err == U_BUFFER_OVERFLOW_ERROR) {
    dst.assign(static_cast<std::size_t>(len) + 1, u'\0');
    err = U_ZERO_ERROR;
    len = u_strToLower(reinterpret_cast<UChar*>(dst.data()), static_cast<int32_t>(dst.size()),
                       reinterpret_cast<const UChar*>(src.data()), static_cast<int32_t>(src.size()),
                       "", &err);
  }
  if (U_FAILURE(err)) return s;
  dst.resize(static_cast<std::size_t>(len));
  return u16_to_u32(dst);
}

bool is_letter(char32_t c) {
  if (c < 0x80) return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z');
  return (U_GET_GC_MASK(static_cast<UChar32>(c)) & U_GC_L_MASK) != 0;
}

bool is_number(char32_t c) {
  if (c < 0x80) return c >= '0' && c <= '9';
  return (U_GET_GC_MASK(static_cast<UChar32>(c)) & U_GC_N_MASK) != 0;
}

// Python str.isspace(): bidi class WS, B or S, or category Zs.
bool is_space(char32_t c) {
  if (c <= 0x20) return c == 0x20 || (c >= 0x09 && c <= 0x0D) || (c >= 0x1C && c <= 0x1F);
  if (c < 0x85) return false;
  return c == 0x85 || c == 0xA0 || c == 0x1680 || (c >= 0x2000 && c <= 0x200A) || c == 0x2028 ||
         c == 0x2029 || c == 0x202F || c == 0x205F || c == 0x3000;
}

// ------------------------------------------------------------------------------------------
// HTML entities: HTML 4.01's 252 names (HTML5 values), &apos;, and the upper-case legacy names.
// legacy = also recognised without the semicolon (Python html.unescape / HTML5 rules).
struct Entity {
  const char* name;
  char32_t cp;
  int legacy;
};
// Sorted by name (byte order) for binary search.
constexpr Entity kEntities[] = {
    {"AElig", 0xC6, 1},     {"AMP", 0x26, 1},      {"Aacute", 0xC1, 1},    {"Acirc", 0xC2, 1},
    {"Agrave", 0xC0, 1},    {"Alpha", 0x391, 0},   {"Aring", 0xC5, 1},     {"Atilde", 0xC3, 1},
    {"Auml", 0xC4, 1},      {"Beta", 0x392, 0},    {"COPY", 0xA9, 1},      {"Ccedil", 0xC7, 1},
    {"Chi", 0x3A7, 0},      {"Dagger", 0x2021, 0}, {"Delta", 0x394, 0},    {"ETH", 0xD0, 1},
    {"Eacute", 0xC9, 1},    {"Ecirc", 0xCA, 1},    {"Egrave", 0xC8, 1},    {"Epsilon", 0x395, 0},
    {"Eta", 0x397, 0},      {"Euml", 0xCB, 1},     {"GT", 0x3E, 1},        {"Gamma", 0x393, 0},
    {"Iacute", 0xCD, 1},    {"Icirc", 0xCE, 1},    {"Igrave", 0xCC, 1},    {"Iota", 0x399, 0},
    {"Iuml", 0xCF, 1},      {"Kappa", 0x39A, 0},   {"LT", 0x3C, 1},        {"Lambda", 0x39B, 0},
    {"Mu", 0x39C, 0},       {"Ntilde", 0xD1, 1},   {"Nu", 0x39D, 0},       {"OElig", 0x152, 0},
    {"Oacute", 0xD3, 1},    {"Ocirc", 0xD4, 1},    {"Ograve", 0xD2, 1},    {"Omega", 0x3A9, 0},
    {"Omicron", 0x39F, 0},  {"Oslash", 0xD8, 1},   {"Otilde", 0xD5, 1},    {"Ouml", 0xD6, 1},
    {"Phi", 0x3A6, 0},      {"Pi", 0x3A0, 0},      {"Prime", 0x2033, 0},   {"Psi", 0x3A8, 0},
    {"QUOT", 0x22, 1},      {"REG", 0xAE, 1},      {"Rho", 0x3A1, 0},      {"Scaron", 0x160, 0},
    {"Sigma", 0x3A3, 0},    {"THORN", 0xDE, 1},    {"Tau", 0x3A4, 0},      {"Theta", 0x398, 0},
    {"Uacute", 0xDA, 1},    {"Ucirc", 0xDB, 1},    {"Ugrave", 0xD9, 1},    {"Upsilon", 0x3A5, 0},
    {"Uuml", 0xDC, 1},      {"Xi", 0x39E, 0},      {"Yacute", 0xDD, 1},    {"Yuml", 0x178, 0},
    {"Zeta", 0x396, 0},     {"aacute", 0xE1, 1},   {"acirc", 0xE2, 1},     {"acute", 0xB4, 1},
    {"aelig", 0xE6, 1},     {"agrave", 0xE0, 1},   {"alefsym", 0x2135, 0}, {"alpha", 0x3B1, 0},
    {"amp", 0x26, 1},       {"and", 0x2227, 0},    {"ang", 0x2220, 0},     {"apos", 0x27, 0},
    {"aring", 0xE5, 1},     {"asymp", 0x2248, 0},  {"atilde", 0xE3, 1},    {"auml", 0xE4, 1},
    {"bdquo", 0x201E, 0},   {"beta", 0x3B2, 0},    {"brvbar", 0xA6, 1},    {"bull", 0x2022, 0},
    {"cap", 0x2229, 0},     {"ccedil", 0xE7, 1},   {"cedil", 0xB8, 1},     {"cent", 0xA2, 1},
    {"chi", 0x3C7, 0},      {"circ", 0x2C6, 0},    {"clubs", 0x2663, 0},   {"cong", 0x2245, 0},
    {"copy", 0xA9, 1},      {"crarr", 0x21B5, 0},  {"cup", 0x222A, 0},     {"curren", 0xA4, 1},
    {"dArr", 0x21D3, 0},    {"dagger", 0x2020, 0}, {"darr", 0x2193, 0},    {"deg", 0xB0, 1},
    {"delta", 0x3B4, 0},    {"diams", 0x2666, 0},  {"divide", 0xF7, 1},    {"eacute", 0xE9, 1},
    {"ecirc", 0xEA, 1},     {"egrave", 0xE8, 1},   {"empty", 0x2205, 0},   {"emsp", 0x2003, 0},
    {"ensp", 0x2002, 0},    {"epsilon", 0x3B5, 0}, {"equiv", 0x2261, 0},   {"eta", 0x3B7, 0},
    {"eth", 0xF0, 1},       {"euml", 0xEB, 1},     {"euro", 0x20AC, 0},    {"exist", 0x2203, 0},
    {"fnof", 0x192, 0},     {"forall", 0x2200, 0}, {"frac12", 0xBD, 1},    {"frac14", 0xBC, 1},
    {"frac34", 0xBE, 1},    {"frasl", 0x2044, 0},  {"gamma", 0x3B3, 0},    {"ge", 0x2265, 0},
    {"gt", 0x3E, 1},        {"hArr", 0x21D4, 0},   {"harr", 0x2194, 0},    {"hearts", 0x2665, 0},
    {"hellip", 0x2026, 0},  {"iacute", 0xED, 1},   {"icirc", 0xEE, 1},     {"iexcl", 0xA1, 1},
    {"igrave", 0xEC, 1},    {"image", 0x2111, 0},  {"infin", 0x221E, 0},   {"int", 0x222B, 0},
    {"iota", 0x3B9, 0},     {"iquest", 0xBF, 1},   {"isin", 0x2208, 0},    {"iuml", 0xEF, 1},
    {"kappa", 0x3BA, 0},    {"lArr", 0x21D0, 0},   {"lambda", 0x3BB, 0},   {"lang", 0x27E8, 0},
    {"laquo", 0xAB, 1},     {"larr", 0x2190, 0},   {"lceil", 0x2308, 0},   {"ldquo", 0x201C, 0},
    {"le", 0x2264, 0},      {"lfloor", 0x230A, 0}, {"lowast", 0x2217, 0},  {"loz", 0x25CA, 0},
    {"lrm", 0x200E, 0},     {"lsaquo", 0x2039, 0}, {"lsquo", 0x2018, 0},   {"lt", 0x3C, 1},
    {"macr", 0xAF, 1},      {"mdash", 0x2014, 0},  {"micro", 0xB5, 1},     {"middot", 0xB7, 1},
    {"minus", 0x2212, 0},   {"mu", 0x3BC, 0},      {"nabla", 0x2207, 0},   {"nbsp", 0xA0, 1},
    {"ndash", 0x2013, 0},   {"ne", 0x2260, 0},     {"ni", 0x220B, 0},      {"not", 0xAC, 1},
    {"notin", 0x2209, 0},   {"nsub", 0x2284, 0},   {"ntilde", 0xF1, 1},    {"nu", 0x3BD, 0},
    {"oacute", 0xF3, 1},    {"ocirc", 0xF4, 1},    {"oelig", 0x153, 0},    {"ograve", 0xF2, 1},
    {"oline", 0x203E, 0},   {"omega", 0x3C9, 0},   {"omicron", 0x3BF, 0},  {"oplus", 0x2295, 0},
    {"or", 0x2228, 0},      {"ordf", 0xAA, 1},     {"ordm", 0xBA, 1},      {"oslash", 0xF8, 1},
    {"otilde", 0xF5, 1},    {"otimes", 0x2297, 0}, {"ouml", 0xF6, 1},      {"para", 0xB6, 1},
    {"part", 0x2202, 0},    {"permil", 0x2030, 0}, {"perp", 0x22A5, 0},    {"phi", 0x3C6, 0},
    {"pi", 0x3C0, 0},       {"piv", 0x3D6, 0},     {"plusmn", 0xB1, 1},    {"pound", 0xA3, 1},
    {"prime", 0x2032, 0},   {"prod", 0x220F, 0},   {"prop", 0x221D, 0},    {"psi", 0x3C8, 0},
    {"quot", 0x22, 1},      {"rArr", 0x21D2, 0},   {"radic", 0x221A, 0},   {"rang", 0x27E9, 0},
    {"raquo", 0xBB, 1},     {"rarr", 0x2192, 0},   {"rceil", 0x2309, 0},   {"rdquo", 0x201D, 0},
    {"real", 0x211C, 0},    {"reg", 0xAE, 1},      {"rfloor", 0x230B, 0},  {"rho", 0x3C1, 0},
    {"rlm", 0x200F, 0},     {"rsaquo", 0x203A, 0}, {"rsquo", 0x2019, 0},   {"sbquo", 0x201A, 0},
    {"scaron", 0x161, 0},   {"sdot", 0x22C5, 0},   {"sect", 0xA7, 1},      {"shy", 0xAD, 1},
    {"sigma", 0x3C3, 0},    {"sigmaf", 0x3C2, 0},  {"sim", 0x223C, 0},     {"spades", 0x2660, 0},
    {"sub", 0x2282, 0},     {"sube", 0x2286, 0},   {"sum", 0x2211, 0},     {"sup", 0x2283, 0},
    {"sup1", 0xB9, 1},      {"sup2", 0xB2, 1},     {"sup3", 0xB3, 1},      {"supe", 0x2287, 0},
    {"szlig", 0xDF, 1},     {"tau", 0x3C4, 0},     {"there4", 0x2234, 0},  {"theta", 0x3B8, 0},
    {"thetasym", 0x3D1, 0}, {"thinsp", 0x2009, 0}, {"thorn", 0xFE, 1},     {"tilde", 0x2DC, 0},
    {"times", 0xD7, 1},     {"trade", 0x2122, 0},  {"uArr", 0x21D1, 0},    {"uacute", 0xFA, 1},
    {"uarr", 0x2191, 0},    {"ucirc", 0xFB, 1},    {"ugrave", 0xF9, 1},    {"uml", 0xA8, 1},
    {"upsih", 0x3D2, 0},    {"upsilon", 0x3C5, 0}, {"uuml", 0xFC, 1},      {"weierp", 0x2118, 0},
    {"xi", 0x3BE, 0},       {"yacute", 0xFD, 1},   {"yen", 0xA5, 1},       {"yuml", 0xFF, 1},
    {"zeta", 0x3B6, 0},     {"zwj", 0x200D, 0},    {"zwnj", 0x200C, 0},
};

const Entity* find_entity(std::u32string_view name) {
  std::string key;
  for (char32_t c : name) {
    if (c >= 0x80) return nullptr;
    key.push_back(static_cast<char>(c));
  }
  const Entity* begin = std::begin(kEntities);
  const Entity* end = std::end(kEntities);
  const Entity* it = std::lower_bound(
      begin, end, key, [](const Entity& e, const std::string& k) { return k.compare(e.name) > 0; });
  if (it != end && key == it->name) return it;
  return nullptr;
}

// windows-1252 meaning of U+0080..U+009F (undefined bytes map to themselves); used by Python's
// numeric character references and by ftfy's fix_c1_controls.
constexpr char32_t kCp1252C1[32] = {0x20AC, 0x81,   0x201A, 0x0192, 0x201E, 0x2026, 0x2020, 0x2021,
                                    0x02C6, 0x2030, 0x0160, 0x2039, 0x0152, 0x8D,   0x017D, 0x8F,
                                    0x90,   0x2018, 0x2019, 0x201C, 0x201D, 0x2022, 0x2013, 0x2014,
                                    0x02DC, 0x2122, 0x0161, 0x203A, 0x0153, 0x9D,   0x017E, 0x0178};

// Python html._replace_charref for a numeric reference with value num (overflow = too big).
std::u32string numeric_charref(std::uint64_t num, bool overflow) {
  if (!overflow) {
    if (num == 0) return U"\uFFFD";
    if (num == 0x0D) return U"\r";
    if (num >= 0x80 && num <= 0x9F) return std::u32string(1, kCp1252C1[num - 0x80]);
  }
  if (overflow || (num >= 0xD800 && num <= 0xDFFF) || num > 0x10FFFF) return U"\uFFFD";
  if ((num >= 0x1 && num <= 0x8) || num == 0xB || (num >= 0xE && num <= 0x1F) ||
      (num >= 0x7F && num <= 0x9F) || (num >= 0xFDD0 && num <= 0xFDEF) ||
      (num & 0xFFFE) == 0xFFFE) {
    return U"";
  }
  return std::u32string(1, static_cast<char32_t>(num));
}

bool is_hex(char32_t c) {
  return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'f') || (c >= 'A' && c <= 'F');
}
int hex_value(char32_t c) {
  if (c <= '9') return static_cast<int>(c - '0');
  if (c <= 'F') return static_cast<int>(c - 'A' + 10);
  return static_cast<int>(c - 'a' + 10);
}

// Python html.unescape:
// &(#[0-9]+;?|#[xX][0-9a-fA-F]+;?|[^\t\n\f <&#;]{1,32};?) with _replace_charref.
std::u32string html_unescape(const std::u32string& s) {
  if (s.find(U'&') == std::u32string::npos) return s;
  std::u32string out;
  out.reserve(s.size());
  const std::size_t n = s.size();
  std::size_t i = 0;
  while (i < n) {
    if (s[i] != U'&') {
      out.push_back(s[i++]);
      continue;
    }
    std::size_t p = i + 1;
    if (p < n && s[p] == U'#') {
      ++p;
      const bool hex = p < n && (s[p] == U'x' || s[p] == U'X');
      const std::size_t d0 = hex ? p + 1 : p;
      std::size_t q = d0;
      std::uint64_t num = 0;
      bool overflow = false;
      while (q < n && (hex ? is_hex(s[q]) : (s[q] >= U'0' && s[q] <= U'9'))) {
        num =
            num * (hex ? 16 : 10) + static_cast<std::uint64_t>(hex ? hex_value(s[q]) : s[q] - U'0');
        if (num > 0x10FFFF) overflow = true, num = 0x110000;
        ++q;
      }
      if (q == d0) {  // "&#" or "&#x" without digits: no match
        out.push_back(s[i++]);
        continue;
      }
      if (q < n && s[q] == U';') ++q;
      out += numeric_charref(num, overflow);
      i = q;
      continue;
    }
    std::size_t q = p;
    while (q < n && q - p < 32) {
      const char32_t c = s[q];
      if (c == U'\t' || c == U'\n' || c == U'\f' || c == U' ' || c == U'<' || c == U'&' ||
          c == U'#' || c == U';') {
        break;
      }
      ++q;
    }
    if (q == p) {
      out.push_back(s[i++]);
      continue;
    }
    const bool semi = q < n && s[q] == U';';
    const std::u32string_view name(s.data() + p, q - p);
    const std::size_t end = semi ? q + 1 : q;
    const Entity* e = find_entity(name);
    if (e != nullptr && (semi || e->legacy)) {
      out.push_back(e->cp);
      i = end;
      continue;
    }
    // Longest prefix of s = name[;] (length >= 2, shorter than s) that is a legacy name.
    const std::size_t s_len = end - p;
    bool done = false;
    for (std::size_t x = s_len - 1; x >= 2 && !done; --x) {
      if (x > name.size()) continue;  // would include the ';'
      const Entity* pe = find_entity(name.substr(0, x));
      if (pe != nullptr && pe->legacy) {
        out.push_back(pe->cp);
        out.append(s, p + x, end - (p + x));
        done = true;
      }
    }
    if (!done) out.append(s, i, end - i);
    i = end;
  }
  return out;
}

// ftfy 6.1.1 unescape_html: &#?[0-9A-Za-z]{1,24}; replaced when it is a known "&name;" or a
// numeric reference that html.unescape consumes entirely.
std::u32string ftfy_unescape_html(const std::u32string& s) {
  if (s.find(U'&') == std::u32string::npos) return s;
  auto alnum = [](char32_t c) {
    return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z');
  };
  std::u32string out;
  const std::size_t n = s.size();
  std::size_t i = 0;
  while (i < n) {
    if (s[i] == U'&') {
      std::size_t p = i + 1;
      const bool hash = p < n && s[p] == U'#';
      if (hash) ++p;
      std::size_t q = p;
      while (q < n && alnum(s[q])) ++q;
      if (q > p && q - p <= 24 && q < n && s[q] == U';') {
        const std::u32string match = s.substr(i, q + 1 - i);
        if (!hash) {
          const Entity* e = find_entity(std::u32string_view(s.data() + p, q - p));
          if (e != nullptr) {
            out.push_back(e->cp);
            i = q + 1;
            continue;
          }
        } else {
          const std::u32string un = html_unescape(match);
          if (un.find(U';') == std::u32string::npos) {
            out += un;
            i = q + 1;
            continue;
          }
        }
        out += match;
        i = q + 1;
        continue;
      }
    }
    out.push_back(s[i++]);
  }
  return out;
}

// ftfy LIGATURES (Latin only).
const char32_t* ligature(char32_t c) {
  switch (c) {
    case 0x0132:
      return U"IJ";
    case 0x0133:
      return U"ij";
    case 0x0149:
      return U"\u02BCn";
    case 0x01C4:
      return U"D\u017D";
    case 0x01C5:
      return U"D\u017E";
    case 0x01C6:
      return U"d\u017E";
    case 0x01C7:
      return U"LJ";
    case 0x01C8:
      return U"Lj";
    case 0x01C9:
      return U"lj";
    case 0x01CA:
      return U"NJ";
    case 0x01CB:
      return U"Nj";
    case 0x01CC:
      return U"nj";
    case 0xFB00:
      return U"ff";
    case 0xFB01:
      return U"fi";
    case 0xFB02:
      return U"fl";
    case 0xFB03:
      return U"ffi";
    case 0xFB04:
      return U"ffl";
    case 0xFB05:
      return U"\u017Ft";
    case 0xFB06:
      return U"st";
    default:
      return nullptr;
  }
}

bool is_ftfy_control(char32_t c) {
  return c <= 0x08 || c == 0x0B || (c >= 0x0E && c <= 0x1F) || c == 0x7F ||
         (c >= 0x206A && c <= 0x206F) || c == 0xFEFF || (c >= 0xFFF9 && c <= 0xFFFC);
}

// One pass of the reproduced ftfy fixers after unescape_html, in fix_text's order.
std::u32string ftfy_char_fixes(const std::u32string& s) {
  static const UNormalizer2* const kNfkc = nfkc();
  std::u32string out;
  out.reserve(s.size());
  for (char32_t c : s) {
    if (c >= 0x80 && c <= 0x9F) c = kCp1252C1[c - 0x80];  // fix_c1_controls
    if (const char32_t* lig = ligature(c)) {              // fix_latin_ligatures
      for (const char32_t* l = lig; *l; ++l) {
        char32_t d = *l;
        if (d == 0x02BC) d = U'\'';  // uncurl_quotes (ŉ -> ʼn -> 'n)
        out.push_back(d);
      }
      continue;
    }
    if (c == 0x3000) {  // fix_character_width
      out.push_back(U' ');
      continue;
    }
    if (c >= 0xFF01 && c <= 0xFFEF) {
      const std::u32string w = icu_normalize(kNfkc, std::u32string(1, c));
      for (char32_t d : w) {
        if (d == 0x02BC || (d >= 0x2018 && d <= 0x201B)) d = U'\'';
        if (d >= 0x201C && d <= 0x201F) d = U'"';
        if (!is_ftfy_control(d)) out.push_back(d);
      }
      continue;
    }
    if (c == 0x02BC || (c >= 0x2018 && c <= 0x201B)) c = U'\'';  // uncurl_quotes
    if (c >= 0x201C && c <= 0x201F) c = U'"';
    if (is_ftfy_control(c)) continue;  // remove_control_chars
    out.push_back(c);
  }
  return out;
}

std::u32string ftfy_subset(std::u32string s) {
  static const UNormalizer2* const kNfc = nfc();
  const bool unescape = s.find(U'<') == std::u32string::npos;  // unescape_html="auto"
  for (int iter = 0; iter < 16; ++iter) {  // fix_text loops until nothing changes
    const std::u32string before = s;
    if (unescape) s = ftfy_unescape_html(s);
    s = ftfy_char_fixes(s);
    s = icu_normalize(kNfc, s);
    if (s == before) break;
  }
  return s;
}

std::u32string strip_collapse(const std::u32string& s) {
  std::u32string out;
  out.reserve(s.size());
  bool pending = false;
  for (char32_t c : s) {
    if (is_space(c)) {
      pending = !out.empty();
      continue;
    }
    if (pending) out.push_back(U' ');
    pending = false;
    out.push_back(c);
  }
  return out;
}

std::u32string clean_u32(std::string_view text) {
  std::u32string s = ftfy_subset(utf8_to_u32(text));
  s = html_unescape(html_unescape(s));
  s = strip_collapse(s);
  return icu_lower(s);
}

// open_clip bytes_to_unicode(): byte -> code point, and the vocabulary order of the bytes.
struct ByteUnicode {
  std::array<char32_t, 256> to_cp{};
  std::array<int, 256> order{};  // order[i] = byte with id i
  ByteUnicode() {
    int k = 0;
    std::array<bool, 256> printable{};
    for (int b = 0; b < 256; ++b) {
      printable[b] = (b >= '!' && b <= '~') || (b >= 0xA1 && b <= 0xAC) || (b >= 0xAE);
    }
    for (int b = 0; b < 256; ++b) {
      if (printable[b]) {
        to_cp[b] = static_cast<char32_t>(b);
        order[k++] = b;
      }
    }
    int extra = 0;
    for (int b = 0; b < 256; ++b) {
      if (!printable[b]) {
        to_cp[b] = static_cast<char32_t>(256 + extra++);
        order[k++] = b;
      }
    }
  }
};

const ByteUnicode& byte_unicode() {
  static const ByteUnicode kTable;
  return kTable;
}

// ------------------------------------------------------------------------------------------
// File reading.

Expected<std::string> read_file_bytes(const std::string& path) {
  std::FILE* f = std::fopen(path.c_str(), "rb");
  if (f == nullptr) {
    const int e = errno;
    return make_error(e == ENOENT ? Status::kNotFound : Status::kIoError,
                      path + ": cannot open BPE merges file: " +
                          std::error_code(e, std::generic_category()).message());
  }
  std::string data;
  char buf[1 << 16];
  std::size_t got;
  while ((got = std::fread(buf, 1, sizeof(buf), f)) > 0) data.append(buf, got);
  const bool err = std::ferror(f) != 0;
  std::fclose(f);
  if (err) return make_error(Status::kIoError, path + ": read error");
  return data;
}

bool ends_with(const std::string& s, const char* suffix) {
  const std::size_t n = std::strlen(suffix);
  return s.size() >= n && s.compare(s.size() - n, n, suffix) == 0;
}

// Inflates every gzip member of in; an Error names the file on a corrupt or truncated stream.
Expected<std::string> gunzip(const std::string& path, const std::string& in) {
  std::string out;
  std::size_t pos = 0;
  while (pos < in.size()) {
    if (in.size() - pos < 2 || static_cast<unsigned char>(in[pos]) != 0x1F ||
        static_cast<unsigned char>(in[pos + 1]) != 0x8B) {
      if (pos == 0) {
        return make_error(Status::kParseError, path + ": not a gzip file (bad magic bytes)");
      }
      // Trailing data after a complete member: zero padding is accepted, anything else is not.
      for (std::size_t i = pos; i < in.size(); ++i) {
        if (in[i] != '\0') {
          return make_error(
              Status::kParseError,
              path + ": trailing garbage after gzip data at byte " + std::to_string(pos));
        }
      }
      break;
    }
    z_stream zs{};
    if (inflateInit2(&zs, 15 + 16) != Z_OK) {
      return make_error(Status::kInternal, path + ": zlib inflateInit2 failed");
    }
    zs.next_in = reinterpret_cast<Bytef*>(const_cast<char*>(in.data() + pos));
    zs.avail_in = static_cast<uInt>(in.size() - pos);
    char buf[1 << 16];
    int rc = Z_OK;
    while (rc == Z_OK) {
      zs.next_out = reinterpret_cast<Bytef*>(buf);
      zs.avail_out = sizeof(buf);
      rc = inflate(&zs, Z_NO_FLUSH);
      out.append(buf, sizeof(buf) - zs.avail_out);
      if (rc == Z_BUF_ERROR && zs.avail_in == 0) break;
    }
    const std::string msg = zs.msg != nullptr ? zs.msg : "";
    const std::size_t consumed = (in.size() - pos) - zs.avail_in;
    inflateEnd(&zs);
    if (rc != Z_STREAM_END) {
      if (rc == Z_BUF_ERROR || (rc == Z_OK && zs.avail_in == 0)) {
        return make_error(Status::kParseError,
                          path + ": truncated gzip stream (unexpected end of file after " +
                              std::to_string(in.size()) + " bytes)");
      }
      return make_error(Status::kParseError, path + ": corrupt gzip stream" +
                                                 (msg.empty() ? "" : ": " + msg) + " (zlib code " +
                                                 std::to_string(rc) + ")");
    }
    pos += consumed;
  }
  return out;
}

bool valid_utf8(std::string_view s, std::size_t& bad_at) {
  const std::u32string u = utf8_to_u32(s);
  // utf8_to_u32 maps invalid input to U+FFFD; distinguish a real U+FFFD by re-encoding.
  if (u32_to_utf8(u) == s) return true;
  std::size_t i = 0;
  std::string re;
  for (char32_t c : u) {
    re.clear();
    append_utf8(re, c);
    if (s.compare(i, re.size(), re) != 0) break;
    i += re.size();
  }
  bad_at = i;
  return false;
}

}  // namespace

// ------------------------------------------------------------------------------------------

struct BpeTokenizer::Cache {
  std::mutex mu;
  std::unordered_map<std::string, std::vector<int>> map;
};

BpeTokenizer::BpeTokenizer() : cache_(std::make_unique<Cache>()) {}
BpeTokenizer::BpeTokenizer(BpeTokenizer&&) noexcept = default;
BpeTokenizer& BpeTokenizer::operator=(BpeTokenizer&&) noexcept = default;
BpeTokenizer::~BpeTokenizer() = default;

Expected<BpeTokenizer> BpeTokenizer::load(const std::string& vocab_path, int num_merges) {
  if (num_merges < 0) {
    return make_error(Status::kInvalidArgument,
                      vocab_path + ": num_merges must be >= 0, got " + std::to_string(num_merges));
  }
  Expected<std::string> raw = read_file_bytes(vocab_path);
  if (!raw) return raw.error();
  std::string text;
  const bool gz = raw->size() >= 2 && static_cast<unsigned char>((*raw)[0]) == 0x1F &&
                  static_cast<unsigned char>((*raw)[1]) == 0x8B;
  if (gz || ends_with(vocab_path, ".gz")) {
    Expected<std::string> inflated = gunzip(vocab_path, *raw);
    if (!inflated) return inflated.error();
    text = std::move(*inflated);
  } else {
    text = std::move(*raw);
  }

  // Split on '\n' (Python str.split('\n')); line 0 is the header. Stops once the lines used
  // are read; at the end of the file, the empty string after a final '\n' is not a line.
  const std::size_t needed = static_cast<std::size_t>(num_merges) + 1;
  std::vector<std::string_view> lines;
  {
    std::size_t start = 0;
    while (lines.size() < needed) {
      const std::size_t nl = text.find('\n', start);
      if (nl == std::string::npos) {
        if (start < text.size()) lines.emplace_back(text.data() + start, text.size() - start);
        break;
      }
      lines.emplace_back(text.data() + start, nl - start);
      start = nl + 1;
    }
  }
  if (lines.size() < needed) {
    return make_error(
        Status::kParseError,
        vocab_path +
            ": truncated BPE merges file: " + std::to_string(lines.empty() ? 0 : lines.size() - 1) +
            " merge lines after the header line, expected at least " + std::to_string(num_merges));
  }

  BpeTokenizer tok;
  tok.num_merges_ = num_merges;
  const ByteUnicode& bu = byte_unicode();
  tok.decoder_.reserve(512 + static_cast<std::size_t>(num_merges) + 2);
  for (int i = 0; i < 256; ++i) {
    std::string s;
    append_utf8(s, bu.to_cp[static_cast<std::size_t>(bu.order[static_cast<std::size_t>(i)])]);
    tok.decoder_.push_back(s);
  }
  for (int i = 0; i < 256; ++i)
    tok.decoder_.push_back(tok.decoder_[static_cast<std::size_t>(i)] + "</w>");

  std::vector<std::pair<std::string_view, std::string_view>> pairs;
  pairs.reserve(static_cast<std::size_t>(num_merges));
  for (std::size_t ln = 1; ln < needed; ++ln) {
    const std::string_view line = lines[ln];
    std::size_t bad_at = 0;
    if (!valid_utf8(line, bad_at)) {
      return make_error(Status::kParseError, vocab_path + ": line " + std::to_string(ln + 1) +
                                                 ": invalid UTF-8 at byte " +
                                                 std::to_string(bad_at) + " of the line");
    }
    // Python str.split(): runs of whitespace separate fields (ASCII whitespace suffices: the
    // byte-to-unicode alphabet has no whitespace).
    std::vector<std::string_view> fields;
    std::size_t i = 0;
    auto ws = [](char c) { return c == ' ' || c == '\t' || c == '\r' || c == '\v' || c == '\f'; };
    while (i < line.size()) {
      while (i < line.size() && ws(line[i])) ++i;
      std::size_t j = i;
      while (j < line.size() && !ws(line[j])) ++j;
      if (j > i) fields.push_back(line.substr(i, j - i));
      i = j;
    }
    if (fields.size() != 2) {
      std::string shown(line.substr(0, 80));
      return make_error(Status::kParseError, vocab_path + ": line " + std::to_string(ln + 1) +
                                                 ": expected a merge 'A B' (2 fields), got " +
                                                 std::to_string(fields.size()) + " fields: '" +
                                                 shown + "'");
    }
    pairs.emplace_back(fields[0], fields[1]);
    std::string merged(fields[0]);
    merged += fields[1];
    tok.decoder_.push_back(std::move(merged));
  }
  tok.sot_id_ = static_cast<int>(tok.decoder_.size());
  tok.decoder_.emplace_back(kSotString);
  tok.eot_id_ = static_cast<int>(tok.decoder_.size());
  tok.decoder_.emplace_back(kEotString);

  tok.encoder_.reserve(tok.decoder_.size() * 2);
  for (std::size_t id = 0; id < tok.decoder_.size(); ++id) {
    tok.encoder_[tok.decoder_[id]] = static_cast<int>(id);  // later entries win
  }
  for (int b = 0; b < 256; ++b) {
    std::string s;
    append_utf8(s, bu.to_cp[static_cast<std::size_t>(b)]);
    tok.byte_sym_[b] = tok.encoder_.at(s);
    tok.byte_sym_end_[b] = tok.encoder_.at(s + "</w>");
  }
  tok.merges_.reserve(pairs.size() * 2);
  for (std::size_t rank = 0; rank < pairs.size(); ++rank) {
    const auto a = tok.encoder_.find(std::string(pairs[rank].first));
    const auto b = tok.encoder_.find(std::string(pairs[rank].second));
    if (a == tok.encoder_.end() || b == tok.encoder_.end()) continue;  // can never be formed
    std::string merged(pairs[rank].first);
    merged += pairs[rank].second;
    const int id = tok.encoder_.at(merged);
    const std::uint64_t key =
        (static_cast<std::uint64_t>(a->second) << 32) | static_cast<std::uint32_t>(b->second);
    tok.merges_[key] = (static_cast<std::uint64_t>(rank) << 32) | static_cast<std::uint32_t>(id);
  }
  return tok;
}

std::string BpeTokenizer::clean(std::string_view text) { return u32_to_utf8(clean_u32(text)); }

std::string BpeTokenizer::clean_canonicalize(std::string_view text) {
  std::u32string s = ftfy_subset(utf8_to_u32(text));
  s = html_unescape(html_unescape(s));
  static constexpr std::string_view kPunctuation = R"(!"#$%&'()*+,-./:;<=>?@[\]^_`{|}~)";
  std::u32string t;
  t.reserve(s.size());
  for (char32_t c : s) {
    if (c == U'_') {
      t.push_back(U' ');
    } else if (c >= 0x80 || kPunctuation.find(static_cast<char>(c)) == std::string_view::npos) {
      t.push_back(c);
    }
  }
  return u32_to_utf8(strip_collapse(icu_lower(t)));
}

void BpeTokenizer::bpe_piece(std::string_view piece, std::vector<int>& out) const {
  {
    std::lock_guard<std::mutex> lock(cache_->mu);
    const auto it = cache_->map.find(std::string(piece));
    if (it != cache_->map.end()) {
      out.insert(out.end(), it->second.begin(), it->second.end());
      return;
    }
  }
  std::vector<int> word;
  word.reserve(piece.size());
  for (std::size_t i = 0; i < piece.size(); ++i) {
    const auto b = static_cast<unsigned char>(piece[i]);
    word.push_back(i + 1 == piece.size() ? byte_sym_end_[b] : byte_sym_[b]);
  }
  std::vector<int> next;
  next.reserve(word.size());
  while (word.size() > 1) {
    std::uint64_t best = UINT64_MAX;  // (rank << 32 | id) of the lowest-rank pair present
    std::uint64_t best_key = 0;
    for (std::size_t i = 0; i + 1 < word.size(); ++i) {
      const std::uint64_t key =
          (static_cast<std::uint64_t>(word[i]) << 32) | static_cast<std::uint32_t>(word[i + 1]);
      const auto it = merges_.find(key);
      if (it != merges_.end() && it->second < best) {
        best = it->second;
        best_key = key;
      }
    }
    if (best == UINT64_MAX) break;
    const int first = static_cast<int>(best_key >> 32);
    const int second = static_cast<int>(best_key & 0xFFFFFFFFu);
    const int merged = static_cast<int>(best & 0xFFFFFFFFu);
    next.clear();
    for (std::size_t i = 0; i < word.size();) {
      if (word[i] == first && i + 1 < word.size() && word[i + 1] == second) {
        next.push_back(merged);
        i += 2;
      } else {
        next.push_back(word[i]);
        ++i;
      }
    }
    word.swap(next);
  }
  out.insert(out.end(), word.begin(), word.end());
  std::lock_guard<std::mutex> lock(cache_->mu);
  cache_->map.emplace(std::string(piece), std::move(word));
}

std::vector<int> BpeTokenizer::encode(std::string_view text) const {
  const std::u32string s = clean_u32(text);
  std::vector<int> ids;
  const std::size_t n = s.size();
  static const std::u32string kSot = U"<start_of_text>";
  static const std::u32string kEot = U"<end_of_text>";
  auto emit = [&](std::size_t b, std::size_t e) {
    std::string bytes = u32_to_utf8(std::u32string_view(s.data() + b, e - b));
    bpe_piece(bytes, ids);
  };
  auto lower_ascii = [](char32_t c) { return (c >= 'A' && c <= 'Z') ? c + 32 : c; };
  std::size_t i = 0;
  while (i < n) {
    const char32_t c = s[i];
    // Specials (open_clip puts them first in the pattern; they map to themselves in the cache).
    if (c == U'<') {
      if (s.compare(i, kSot.size(), kSot) == 0) {
        ids.push_back(sot_id_);
        i += kSot.size();
        continue;
      }
      if (s.compare(i, kEot.size(), kEot) == 0) {
        ids.push_back(eot_id_);
        i += kEot.size();
        continue;
      }
    }
    if (c == U'\'' && i + 1 < n) {
      const char32_t c1 = lower_ascii(s[i + 1]);
      const char32_t c2 = i + 2 < n ? lower_ascii(s[i + 2]) : 0;
      std::size_t len = 0;
      if (c1 == 's' || c1 == 't' || c1 == 'm' || c1 == 'd') {
        len = 2;
      } else if ((c1 == 'r' && c2 == 'e') || (c1 == 'v' && c2 == 'e') || (c1 == 'l' && c2 == 'l')) {
        len = 3;
      }
      if (len > 0) {
        emit(i, i + len);
        i += len;
        continue;
      }
    }
    if (is_letter(c)) {
      std::size_t j = i + 1;
      while (j < n && is_letter(s[j])) ++j;
      emit(i, j);
      i = j;
      continue;
    }
    if (is_number(c)) {
      emit(i, i + 1);
      ++i;
      continue;
    }
    if (is_space(c)) {
      ++i;
      continue;
    }
    std::size_t j = i + 1;
    while (j < n && !is_space(s[j]) && !is_letter(s[j]) && !is_number(s[j])) ++j;
    emit(i, j);
    i = j;
  }
  return ids;
}

std::vector<int> BpeTokenizer::encode_with_specials(std::string_view text) const {
  std::vector<int> ids;
  ids.push_back(sot_id_);
  const std::vector<int> body = encode(text);
  ids.insert(ids.end(), body.begin(), body.end());
  ids.push_back(eot_id_);
  return ids;
}

namespace {

Expected<std::string> decode_impl(const std::vector<std::string>& decoder, std::span<const int> ids,
                                  bool skip_specials, int sot, int eot) {
  static const std::array<int, 0x200> kByteOf = [] {
    std::array<int, 0x200> t{};
    t.fill(-1);
    const ByteUnicode& bu = byte_unicode();
    for (int b = 0; b < 256; ++b) t[bu.to_cp[static_cast<std::size_t>(b)]] = b;
    return t;
  }();
  std::string bytes;
  for (const int id : ids) {
    if (id < 0 || id >= static_cast<int>(decoder.size())) {
      return make_error(Status::kOutOfRange, "BPE decode: id " + std::to_string(id) +
                                                 " outside [0, " + std::to_string(decoder.size()) +
                                                 ")");
    }
    if (skip_specials && (id == sot || id == eot)) continue;
    for (char32_t c : utf8_to_u32(decoder[static_cast<std::size_t>(id)])) {
      if (c >= kByteOf.size() || kByteOf[c] < 0) {
        return make_error(Status::kParseError,
                          "BPE decode: token " + std::to_string(id) + " ('" +
                              decoder[static_cast<std::size_t>(id)] +
                              "') has a character outside the byte-to-unicode alphabet");
      }
      bytes.push_back(static_cast<char>(kByteOf[c]));
    }
  }
  const std::string text = u32_to_utf8(utf8_to_u32(bytes));  // errors="replace"
  std::string out;
  out.reserve(text.size());
  for (std::size_t i = 0; i < text.size();) {
    if (text.compare(i, 4, "</w>") == 0) {
      out.push_back(' ');
      i += 4;
    } else {
      out.push_back(text[i++]);
    }
  }
  return out;
}

}  // namespace

Expected<std::string> BpeTokenizer::decode(std::span<const int> ids) const {
  return decode_impl(decoder_, ids, false, sot_id_, eot_id_);
}

Expected<std::string> BpeTokenizer::decode_clean(std::span<const int> ids) const {
  Expected<std::string> raw = decode_impl(decoder_, ids, true, sot_id_, eot_id_);
  if (!raw) return raw;
  return u32_to_utf8(strip_collapse(utf8_to_u32(*raw)));
}

const std::string& BpeTokenizer::token_string(int id) const {
  static const std::string kEmpty;
  if (id < 0 || id >= vocab_size()) return kEmpty;
  return decoder_[static_cast<std::size_t>(id)];
}

int BpeTokenizer::token_id(std::string_view token) const {
  const auto it = encoder_.find(std::string(token));
  return it == encoder_.end() ? -1 : it->second;
}

}  // namespace anomnovic::runtime
