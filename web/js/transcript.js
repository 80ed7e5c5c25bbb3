// Transcripts a user drops beside a recording, read the way `recell` reads
// them (src/text.rs): a GENEA TSV (`start<TAB>end<TAB>text`, several tokens
// in a row share its time evenly, a row without text is a pause) or a Praat
// TextGrid (long or short format; the interval tier named "word" or "words",
// else the only interval tier; empty intervals are gaps, an interval of several
// tokens is split as a TSV row is). Both give
// `{word, start, end}` objects as the protocol's `words` message holds them.

export class TranscriptError extends Error {}

export function parseTranscript(name, text) {
  return /\.textgrid$/i.test(name) ? parseTextGrid(text) : parseTsv(text);
}

export function parseTsv(text) {
  const words = [];
  text.split(/\r?\n/).forEach((line, index) => {
    if (!line.trim()) return;
    const [startField = '', endField = '', ...rest] = line.split('\t');
    const start = Number(startField.trim());
    const end = Number(endField.trim());
    if (!Number.isFinite(start) || startField.trim() === '') {
      throw new TranscriptError(`line ${index + 1}: start time '${startField}' is not a number`);
    }
    if (!Number.isFinite(end) || endField.trim() === '') {
      throw new TranscriptError(`line ${index + 1}: end time '${endField}' is not a number`);
    }
    if (start < 0 || end < start) {
      throw new TranscriptError(`line ${index + 1}: the span ${start}..${end} s is not valid`);
    }
    words.push(...splitRow(rest.join('\t'), start, end));
  });
  return words;
}

function splitRow(text, start, end) {
  const tokens = text.split(/\s+/).filter(Boolean);
  if (tokens.length === 0) return [{ word: ' ', start, end }];
  const share = (end - start) / tokens.length;
  return tokens.map((word, i) => ({
    word,
    start: start + share * i,
    end: i + 1 === tokens.length ? end : start + share * (i + 1),
  }));
}

// The values of a TextGrid in order (numbers, quoted texts, <exists>): the
// long and short formats hold the same sequence once labels are dropped.
function textGridValues(text) {
  const values = [];
  const pattern = /"((?:[^"]|"")*)"|\[[^\]]*\]|(<exists>)|([^\s"[]+)/g;
  for (const match of text.matchAll(pattern)) {
    if (match[1] !== undefined) values.push({ text: match[1].replaceAll('""', '"') });
    else if (match[2]) values.push({ exists: true });
    else if (match[3] !== undefined && match[3] !== '' && Number.isFinite(Number(match[3]))) {
      values.push({ number: Number(match[3]) });
    }
  }
  return values;
}

export function parseTextGrid(source) {
  const values = textGridValues(source);
  let at = 0;
  const next = (what, kind) => {
    const value = values[at++];
    if (!value || !(kind in value)) throw new TranscriptError(`TextGrid: expected ${what}`);
    return value[kind];
  };
  if (next('the file type', 'text') !== 'ooTextFile') throw new TranscriptError('not a Praat TextGrid file');
  if (next('the object class', 'text') !== 'TextGrid') throw new TranscriptError('not a TextGrid');
  next('xmin', 'number');
  next('xmax', 'number');
  next('<exists>', 'exists');
  const tierCount = next('the tier count', 'number');
  const tiers = [];
  for (let t = 0; t < tierCount; t++) {
    const kind = next('a tier class', 'text');
    const name = next('a tier name', 'text');
    next('xmin', 'number');
    next('xmax', 'number');
    const size = next('the interval count', 'number');
    const intervals = [];
    for (let i = 0; i < size; i++) {
      if (kind === 'IntervalTier') {
        const start = next('an interval start', 'number');
        const end = next('an interval end', 'number');
        const label = next('an interval text', 'text');
        if (label.trim()) intervals.push(...splitRow(label, start, end));
      } else {
        next('a point time', 'number');
        next('a point mark', 'text');
      }
    }
    if (kind === 'IntervalTier') tiers.push({ name, intervals });
  }
  const named = tiers.find((tier) => /^words?$/i.test(tier.name));
  if (named) return named.intervals;
  if (tiers.length === 1) return tiers[0].intervals;
  throw new TranscriptError('TextGrid: no interval tier named "words" (and more than one interval tier)');
}
