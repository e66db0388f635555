# `make test` and `make demo` set themselves up on a fresh machine: a virtual environment from the
# requirements (requirements.txt: every role of requirements/, versions pinned in
# requirements/constraints.txt) and Debian's libllvm19 for Mitsuba's LLVM backend.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test llvm native benchmark benchmark-renderer contact-sheet train-data test-data records train-data-2 val-data-2 test-data-2 records-2 train-data-3 val-data-3 records-3 train-3 ship-3 train-dpcn-3 train-2 ship-2 train-dpcn train train-continue results heldout-data heldout-refine heldout-table heldout-exposure experiments recipe claims-data claims-records claims export notebook clean-venv

$(STAMP): requirements.txt $(wildcard requirements/*.txt)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt
	touch $(STAMP)

# The main job: render a built-in scene (a family the model was not trained on), denoise it with
# the shipped weights, compare with the reference and Open Image Denoise (out/demo/).
demo: $(STAMP) llvm native
	$(PY) demo.py

llvm:
	@scripts/ensure_libllvm19.sh > /dev/null

# The native kernel-application op (optional at run time: the XLA implementation is the fallback).
native: $(STAMP)
	TF_CPP_MIN_LOG_LEVEL=3 $(PY) native/build.py

test: $(STAMP) llvm native
	$(PY) -m pytest -q tests

# The network's speed, the renderer's, the evaluate command against the bare two-network stack and
# training against the bare forward + backward (issue 31's ratios, medians of 3, with where the time goes).
benchmark: $(STAMP) llvm native
	$(PY) benchmarks/benchmark_network.py
	$(PY) benchmarks/benchmark_renderer.py
	$(PY) benchmarks/benchmark_evaluation.py --sections=0,1
	$(PY) benchmarks/benchmark_training.py --steps=20 --evalTiles=none

benchmark-renderer: $(STAMP) llvm
	$(PY) benchmarks/benchmark_renderer.py

# One variant of each of the six original scene families, noisy (16 spp) and reference, as PNG
# contact sheets in docs/ (the random family: make contact-sheet-random).
contact-sheet: $(STAMP) llvm
	$(PY) -m renderer dataset --outputDir=out/contact_sheet --families=cornell,studio,caustics,textured,clutter,gallery \
		--variants=1 --firstVariant=7 --spp=16 --referenceSpp=1024 --width=160 --height=120 --exposure=none
	$(PY) -m renderer contact-sheet --output=docs/contact_sheet_noisy.png out/contact_sheet/input/*.exr
	$(PY) -m renderer contact-sheet --output=docs/contact_sheet_reference.png out/contact_sheet/gt/*.exr

clean-venv:
	rm -rf $(VENV)

# --- The shipped model's data, training and results (issue 7) ---------------------------------
TRAIN_FAMILIES := cornell,studio,caustics,textured,clutter
train-data: $(STAMP) llvm
	$(PY) -m renderer dataset --outputDir=data/train --families=$(TRAIN_FAMILIES) --variants=8 --firstVariant=0 \
		--spp=4,8,16,32,64 --referenceSpp=1024 --width=256 --height=256 --exposure=none

# Held-out variants of the training families, and the gallery family, never used in training.
test-data: $(STAMP) llvm
	$(PY) -m renderer dataset --outputDir=data/test --families=$(TRAIN_FAMILIES) --variants=2 --firstVariant=100 \
		--spp=4,16,64 --referenceSpp=1024 --width=256 --height=256 --exposure=none
	$(PY) -m renderer dataset --outputDir=data/test --families=gallery --variants=3 --firstVariant=0 \
		--spp=4,16,64 --referenceSpp=1024 --width=256 --height=256 --exposure=none

records: $(STAMP) train-data test-data
	$(PY) denoiser.py --mode=data --inputDir=data/train/input --gtDir=data/train/gt --outputDir=data/records
	$(PY) denoiser.py --mode=data --inputDir=data/test/input --gtDir=data/test/gt --outputDir=data/val_records \
		--numPatchSamples=4

# --- The second dataset (issue 16): more families, references converged per family, exposure by
# the rule of renderer/dataset.py. REFERENCE_SPP_2 comes from docs/convergence.json
# (python -m reports.convergence: a reference's own relMSE <= 5e-4). gallery stays out of training
# (the held-out family), and the hand-written scenes of renderer/xml_scenes come from no family.
TRAIN_FAMILIES_2 := cornell,studio,caustics,textured,clutter,finedetail,skyview,glossy,glassware
REFERENCE_SPP_2 := 2048,cornell=4096,clutter=1024,gallery=4096,glassware=8192
XML_SCENES := renderer/xml_scenes/tabletop.xml,renderer/xml_scenes/hallway.xml
train-data-2: $(STAMP) llvm
	$(PY) -m renderer dataset --outputDir=data/train2 --families=$(TRAIN_FAMILIES_2) --variants=9 --firstVariant=0 \
		--spp=4,8,16,32,64 --referenceSpp=$(REFERENCE_SPP_2) --width=256 --height=256

test-data-2: $(STAMP) llvm
	$(PY) -m renderer dataset --outputDir=data/test2 --families=$(TRAIN_FAMILIES_2) --variants=2 --firstVariant=100 \
		--spp=4,16,64 --referenceSpp=$(REFERENCE_SPP_2) --width=256 --height=256
	$(PY) -m renderer dataset --outputDir=data/test2 --families=gallery --variants=3 --firstVariant=0 \
		--spp=4,16,64 --referenceSpp=$(REFERENCE_SPP_2) --width=256 --height=256
	$(PY) -m renderer dataset --outputDir=data/test2 --families=$(XML_SCENES) --variants=1 --firstVariant=0 \
		--spp=4,16,64 --referenceSpp=$(REFERENCE_SPP_2) --width=256 --height=256

# The validation set that decides whether new weights are committed: one more held-out variant of
# each training family (variant 200), apart from the test set, so the test table is not the
# frames that chose the weights.
val-data-2: $(STAMP) llvm
	$(PY) -m renderer dataset --outputDir=data/val2 --families=$(TRAIN_FAMILIES_2) --variants=1 --firstVariant=200 \
		--spp=4,16,64 --referenceSpp=$(REFERENCE_SPP_2) --width=256 --height=256

records-2: $(STAMP) train-data-2 val-data-2
	$(PY) denoiser.py --mode=data --inputDir=data/train2/input --gtDir=data/train2/gt --outputDir=data/records2
	$(PY) denoiser.py --mode=data --inputDir=data/val2/input --gtDir=data/val2/gt --outputDir=data/val_records2 \
		--numPatchSamples=8

# Resumable: the same command continues from its run folder's checkpoints. The learning rates are
# the defaults (the paper's 1e-5, fine-tuning 1e-6): the shipped weights' 1e-4 collapses the
# specular network within 100 steps (docs/experiments/results.md, configuration lr-1e-4).
TRAIN_FLAGS := --numIterations=8600 --fineTuneIterations=900 \
	--validationEvery=500 --checkpointEvery=250 --summaryEvery=25
train: $(STAMP) native
	$(PY) denoiser.py --mode=train --outputDir=data/records --validationDir=data/val_records \
		--checkpointDir=runs/kpcn $(TRAIN_FLAGS)

# A new run that starts from the shipped weights.
train-continue: $(STAMP) native
	$(PY) denoiser.py --mode=train --outputDir=data/records --validationDir=data/val_records \
		--checkpointDir=runs/kpcn-continued --initWeights=weights/kpcn.weights.h5 $(TRAIN_FLAGS)

# --- Training on the second dataset (issue 16): from the shipped weights, in calls of TRAIN_SECONDS
# each (the same command resumes the run); `make ship-2` then ships the run's weights only when
# they validate better on data/val_records2 (reports/ship.py), recording the run either way.
TRAIN_SECONDS ?= 3600
# Phase 1 was 12,000 steps until step 7,500 of runs/kpcn3; lengthened so the issue's 3 h end in phase 2.
TRAIN_FLAGS_2 := --numIterations=14000 --fineTuneIterations=1500 \
	--validationEvery=500 --checkpointEvery=250 --summaryEvery=25
train-2: $(STAMP) native
	$(PY) denoiser.py --mode=train --outputDir=data/records2 --validationDir=data/val_records2 \
		--checkpointDir=runs/kpcn3 --initWeights=weights/kpcn.weights.h5 $(TRAIN_FLAGS_2) --maxTrainSeconds=$(TRAIN_SECONDS)

ship-2: $(STAMP)
	$(PY) -m reports.ship --checkpointDir=runs/kpcn3 --validationDir=data/val_records2 --name=kpcn --note="$(NOTE)"

# DPCN (direct prediction, the paper's comparison) at a smaller budget, from scratch.
DPCN_FLAGS := --model=DPCN --numIterations=3000 --fineTuneIterations=300 \
	--validationEvery=500 --checkpointEvery=250 --summaryEvery=25
train-dpcn: $(STAMP) native
	$(PY) denoiser.py --mode=train --outputDir=data/records2 --validationDir=data/val_records2 \
		--checkpointDir=runs/dpcn $(DPCN_FLAGS) --maxTrainSeconds=$(TRAIN_SECONDS)
	$(PY) -m reports.ship --checkpointDir=runs/dpcn --validationDir=data/val_records2 --name=dpcn --note="$(NOTE)"

# --- The third dataset (issues 27 and 28): random scenes (renderer/random_scenes.py) at every sample
# count from 1 (the families' data is the second dataset's, 4-64 spp, 256x256). 128x128 random
# frames keep a variant at 50 s to a minute on the 2-core CPU, so the 400 variants are some 5.5-7 h
# (resumable: the same command renders what is missing; run it over several sessions, or shard it
# with --shard/--numShards). Random variants 0-399 train, 900-923 validate (the frames that decide
# shipping), 1001-1008 are the held-out set's: none is another's. Each 128^2 frame gives
# RANDOM_PATCHES patches of 65^2: the most that keep each pixel in at most MAX_PATCH_OVERLAP = 4 patches
# on average (utilities.patch_count, format §6: 4 x 128^2 / 65^2 = 15; 97^2 patches get 6).
RANDOM_SPP := 1,2,4,8,16,32,64
RANDOM_VARIANTS ?= 400
RANDOM_PATCHES := 15
RANDOM_FLAGS := --families=random --spp=$(RANDOM_SPP) --referenceSpp=4096 --width=128 --height=128
train-data-3: $(STAMP) llvm
	$(PY) -m renderer dataset --outputDir=data/train3 $(RANDOM_FLAGS) --variants=$(RANDOM_VARIANTS) --firstVariant=0

val-data-3: $(STAMP) llvm
	$(PY) -m renderer dataset --outputDir=data/val3 $(RANDOM_FLAGS) --variants=24 --firstVariant=900

# Records in format kpcn-patches/2 (linear radiance: --exposureAugmentation exposes each patch).
records-3: $(STAMP) train-data-3 val-data-3
	$(PY) denoiser.py --mode=data --inputDir=data/train3/input --gtDir=data/train3/gt --outputDir=data/records3 \
		--numPatchSamples=$(RANDOM_PATCHES)
	$(PY) denoiser.py --mode=data --inputDir=data/val3/input --gtDir=data/val3/gt --outputDir=data/val_records3 \
		--numPatchSamples=8

# Issue 26 item 3 / issue 28: from the shipped weights on the random scenes, every patch exposed by
# up to +-4 stops (--exposureAugmentation, the default), in calls of TRAIN_SECONDS (the same command
# resumes). TRAIN_FLAGS_3 holds the fine-tuning settings of docs/experiments/findings.md: the specular
# network at 1e-6 (at the paper's 1e-5 its log-space loss unlearns the firefly removal the shipped
# weights have), gradients clipped at norm 1, each patch's loss weighed back to its exposure, no
# phase 2; validated at -4, 0 and +4 stops. `make ship-3` ships the run's weights only when they
# validate better on data/val_records3 (reports/ship.py, at the same stops), recording it either way.
TRAIN_FLAGS_3 ?= --numIterations=20000 --fineTuneIterations=0 --specularLearningRate=1e-6 --clipGradientNorm=1 \
	--exposureNormalizedLoss --validationExposures=-4,0,4 --validationEvery=1000 --checkpointEvery=250 \
	--summaryEvery=25
# RUN_3: the run folder (runs/kpcn-random holds the run on renderer-1 data that the shipped weights
# come from; a run on renderer-3 data starts a folder of its own).
RUN_3 ?= runs/kpcn-r3
train-3: $(STAMP) native
	$(PY) denoiser.py --mode=train --outputDir=data/records3 --validationDir=data/val_records3 \
		--checkpointDir=$(RUN_3) --initWeights=weights/kpcn.weights.h5 $(TRAIN_FLAGS_3) \
		--maxTrainSeconds=$(TRAIN_SECONDS)

ship-3: $(STAMP)
	$(PY) -m reports.ship --checkpointDir=$(RUN_3) --validationDir=data/val_records3 --name=kpcn --note="$(NOTE)" \
		--validationExposures=-4,0,4

# DPCN on the same data (issue 28 item 2): from scratch, as the paper trains it (its shipped weights,
# trained 0.35 h on the families' records, output values near float32's largest on these frames, so a
# run from them stops at once on an infinite final loss), both networks at the paper's 1e-5, the same
# clipping, augmentation and validation; shipped (as weights/dpcn.weights.h5) only when it validates
# better. It resumes like train-3.
DPCN_RUN_3 ?= runs/dpcn-r3
TRAIN_FLAGS_DPCN_3 ?= --model=DPCN --numIterations=20000 --fineTuneIterations=0 --clipGradientNorm=1 \
	--exposureNormalizedLoss --validationExposures=-4,0,4 --validationEvery=1000 --checkpointEvery=250 \
	--summaryEvery=25
train-dpcn-3: $(STAMP) native
	$(PY) denoiser.py --mode=train --outputDir=data/records3 --validationDir=data/val_records3 \
		--checkpointDir=$(DPCN_RUN_3) $(TRAIN_FLAGS_DPCN_3) \
		--maxTrainSeconds=$(TRAIN_SECONDS)
	$(PY) -m reports.ship --checkpointDir=$(DPCN_RUN_3) --validationDir=data/val_records3 --name=dpcn \
		--note="$(NOTE)" --validationExposures=-4,0,4

# The README's table (4, 16 and 64 spp; noisy, KPCN, DPCN, OIDN), per-scene images, error against time,
# and the exposure sweep (issue 26: -4 ... +4 stops with --exposure=none, auto as rendered).
results: $(STAMP) llvm native test-data-2
	$(PY) -m reports.compare --mode=table --inputDir=data/test2/input --gtDir=data/test2/gt --spp=4,16,64 \
		--imageSpp=16 --output=docs/results
	$(PY) -m reports.compare --mode=timing --scene=gallery --variant=0 --maxSpp=64 --output=docs/timing
	$(PY) -m reports.compare --mode=exposure --inputDir=data/test2/input --gtDir=data/test2/gt --spp=4,16,64 \
		--output=docs/exposure

# --- The held-out set (issue 27 item 4, issue 30 item 2), rendered once with what every method needs:
# the half buffers NFOR filters against each other (--passes=0: 2 spp in two passes, 4, 16 and 64 in
# four, two a half; 1 spp one render, no halves), at HELDOUT_SPP. Scenes training never sees:
# random variants 1001-1008 (training and validation take variants below 1000 of --sceneSeed=0, so
# none of theirs is one of these), the gallery family (3 variants) and the hand-written scenes of
# renderer/xml_scenes (from no family). Reference counts: 4096 (docs/convergence.json's largest for
# the families in this set, gallery and cornell; the random ones unmeasured), more where data/test2's 256x256 references measured above
# 5e-4 (gallery_0001 0.0019 at 4096, hallway 0.0035 and tabletop 0.0010 at 2048) and for the lights
# seen through glass or a narrow opening (guesses): check the table's "reference's own relMSE"
# column (its summary names every reference above 5e-4) and render those again with more.
# 128x128, the size docs/heldout/ and docs/heldout_exposure/ were made at (on the 2-core CPU 38 min
# to render and refine all but narrow_opening, whose reference takes 2 h more); HELDOUT_WIDTH /
# HELDOUT_HEIGHT change it (256x256 costs 4x; a dataset folder refuses renders of another size, so
# move data/heldout aside first).
HELDOUT_WIDTH ?= 128
HELDOUT_HEIGHT ?= 128
HELDOUT_SPP := 1,2,4,16,64
comma := ,
space := $(subst ,, )
HELDOUT_SCENES := tabletop hallway fine_geometry narrow_opening env_small_emitter glass_over_light
HELDOUT_XML := $(subst $(space),$(comma),$(HELDOUT_SCENES:%=renderer/xml_scenes/%.xml))
REFERENCE_SPP_HELDOUT := $(subst $(space),$(comma),4096 gallery=16384 hallway=16384 tabletop=8192 \
	narrow_opening=16384 env_small_emitter=8192 glass_over_light=16384)
HELDOUT_FLAGS := --outputDir=data/heldout --spp=$(HELDOUT_SPP) --passes=0 --halfBuffers \
	--referenceSpp=$(REFERENCE_SPP_HELDOUT) --width=$(HELDOUT_WIDTH) --height=$(HELDOUT_HEIGHT)
heldout-data: $(STAMP) llvm
	$(PY) -m renderer dataset $(HELDOUT_FLAGS) --families=random --variants=8 --firstVariant=1001
	$(PY) -m renderer dataset $(HELDOUT_FLAGS) --families=gallery --variants=3 --firstVariant=0
	$(PY) -m renderer dataset $(HELDOUT_FLAGS) --families=$(HELDOUT_XML) --variants=1 --firstVariant=0

# References the table measured above 5e-4 at their first count, given the samples 1/N says they
# need (renderer refine adds them to the ones there; measured at 128x128). narrow_opening: 0.016 at
# 16,384, 0.0040 at 65,536 (1/N holds), so 655,360 for 0.0004 (some 2 h on the 2-core CPU; refine
# writes it every 65,536 samples, --chunkSpp, so an interrupted run resumes there). The random variants are
# 1001-1008: random_1000's reference (0.15 at 4,096 spp, caustic fireflies) would need ~300x, some
# 6 h of this CPU, so that variant was replaced by the next one (issue 27: every reference <= 5e-4).
HELDOUT_REFINE := random_1003=8192,random_1004=8192,random_1006=16384,random_1007=16384,random_1008=8192,hallway_0000=32768,\
	glass_over_light_0000=32768,narrow_opening_0000=655360
heldout-refine: $(STAMP) llvm heldout-data
	$(PY) -m renderer refine --outputDir=data/heldout --references=$(subst $(space),,$(HELDOUT_REFINE))

# The held-out table in docs/heldout/ (results.md, results.csv, a PNG per scene at 4 spp): noisy,
# KPCN, DPCN (where weights/dpcn.weights.h5 exists), OIDN and NFOR (from 2 spp) with today's
# weights, relMSE, edge relMSE, SSIM, PSNR and seconds. NFOR is the slow one: about 6 s a 128x128
# frame on the 2-core CPU (docs/heldout/results.md), some 7 min for its 68 frames (4x that at 256x256).
heldout-table: $(STAMP) llvm native heldout-refine
	$(PY) -m reports.compare --mode=table --inputDir=data/heldout/input --gtDir=data/heldout/gt \
		--spp=$(HELDOUT_SPP) --imageSpp=4 --output=docs/heldout

# Issue 26's exposure sweep on the held-out set: each frame at 1, 4, 16 and 64 spp made 2^-4 ... 2^4
# times brighter, --exposure=none, scored after scaling back; auto as rendered (docs/heldout_exposure/).
heldout-exposure: $(STAMP) llvm native heldout-refine
	$(PY) -m reports.compare --mode=exposure --inputDir=data/heldout/input --gtDir=data/heldout/gt \
		--spp=1,4,16,64 --output=docs/heldout_exposure

# The teaching notebook, executed, as HTML (out/notebook/kpcn_walkthrough.html).
notebook: $(STAMP) llvm native
	$(PY) -m nbconvert --to html --execute --ExecutePreprocessor.timeout=1200 \
		--output-dir out/notebook notebooks/kpcn_walkthrough.ipynb

# The shipped model as a TensorFlow SavedModel that loads without this repository (README).
export: $(STAMP)
	$(PY) denoiser.py --mode=export --precision=float32 --output=out/kpcn.savedmodel

# Named configurations trained at an equal budget (issue 15): runs/experiments/, docs/experiments/.
# Resumable (EXPERIMENT_FLAGS=--maxSeconds=N stops in time; the same command goes on).
experiments: $(STAMP) native records
	$(PY) -m reports.experiments $(EXPERIMENT_FLAGS)


# The same runner on the random scenes: issue 30's claims at the paper's batch of 5 and 3,000 steps,
# and issue 28's recipe, its levers at equal wall-clock time (RECIPE_SECONDS of training a run; the steps
# follow from each configuration's step time, measured once and kept in docs/experiments/recipe/runs/
# budgets.json). Both run on one set that a session renders itself (data/claims/, EXPERIMENT_DATA; the
# recipe adds RANDOM_BASE, the claims CLAIMS_BASE, in float32 on every machine): a
# session may start on a new machine without data/ or runs/ (three times so far), and only what is
# committed survives, i.e. the complete runs' records in docs/experiments/<claims|recipe>/runs/ (the
# report reads them and does not train those runs again). The first CLAIMS_TRAIN_VARIANTS random
# variants give 64 x 7 x 15 = 6,720 patches and render in ~40 min on the AMX Xeon (~70 on the AVX2
# EPYC); 3,000 steps of 5 see each ~2.2 times, an hour of the recipe on the AMX Xeon ~4 times (at
# exposures drawn anew each time, --exposureAugmentation). Validation: the 672 patches of
# CLAIMS_VAL_VARIANTS variants of the validation range. The scenes are those of train-data-3 and
# val-data-3 (the same variants, rendered alike), in folders of their own so the set does not grow
# with what else a session renders. Resumable (EXPERIMENT_FLAGS=--maxSeconds=N; the same command goes on).
# A configuration that changes the records (kernel size, decomposition, patch size) makes its own
# set from data/claims/train when it trains, deleted once its seeds are done (--dropRecords).
# Every configuration of both trains from scratch at 1e-4 with gradients clipped at norm 1 (RANDOM_BASE):
# at the paper's 1e-5 the base, from scratch on these records, still validated worse than the noisy
# input after 1,500 steps (ratio to noisy 2.2, the same without augmentation after 600: 1.5), while
# at 1e-4 with clipping it was at 0.25 after 600 (docs/experiments/findings.md). The shipped weights are
# scored on the same validation patches in each results.md (--referenceWeights): what a run must beat.
RANDOM_BASE_FLAGS := learningRate=1e-4,clipGradientNorm=1
RANDOM_BASE := --base=$(RANDOM_BASE_FLAGS)
CLAIMS_TRAIN_VARIANTS := 64
CLAIMS_VAL_VARIANTS := 12
EXPERIMENT_DATA := --trainDir=data/claims/train --testDir=data/claims/val --recordsDir=data/claims/records \
	--validationDir=data/claims/val_records --dropRecords --referenceWeights=weights/kpcn.weights.h5
EXPERIMENT_SET := $(EXPERIMENT_DATA) $(RANDOM_BASE)
claims-data: $(STAMP) llvm
	$(PY) -m renderer dataset --outputDir=data/claims/val $(RANDOM_FLAGS) --variants=$(CLAIMS_VAL_VARIANTS) \
		--firstVariant=900
	$(PY) -m renderer dataset --outputDir=data/claims/train $(RANDOM_FLAGS) --variants=$(CLAIMS_TRAIN_VARIANTS) \
		--firstVariant=0

claims-records: $(STAMP) claims-data
	$(PY) denoiser.py --mode=data --inputDir=data/claims/train/input --gtDir=data/claims/train/gt \
		--outputDir=data/claims/records --numPatchSamples=$(RANDOM_PATCHES)
	$(PY) denoiser.py --mode=data --inputDir=data/claims/val/input --gtDir=data/claims/val/gt \
		--outputDir=data/claims/val_records --numPatchSamples=8

# Issue 30's claims: two seeds of every claim, ten validations a run. In float32 on every machine: the
# claims are about the architecture, and --precision=auto would train in mixed bfloat16 on an AMX Xeon
# (3-6x faster there) but in float32 on the AVX2 EPYC, where the base's two seeds trained; their L1s
# differ by 1%, less than a change of dtype may move them. (The base's records, --precision=auto
# resolved to float32 in every call, stand: reports/experiments.py same_flags.) The recipe keeps auto:
# its levers are compared at equal wall-clock time, where the dtype is part of the budget.
CLAIM_CONFIGS := base,kernel-11,kernel-5,no-decomposition,dpcn
CLAIMS_BASE := --base=$(RANDOM_BASE_FLAGS),precision=float32
claims: $(STAMP) native claims-records
	$(PY) -m reports.experiments --configs=$(CLAIM_CONFIGS) --seeds=0,1 --validationsPerRun=10 --steps=3000 \
		$(EXPERIMENT_DATA) $(CLAIMS_BASE) --runsDir=runs/claims --output=docs/experiments/claims $(EXPERIMENT_FLAGS)

# Issue 28's recipe, in the order the runs go: the levers most likely to matter first. The base twice
# (seeds 0 and 1: the spread every verdict is read against), each lever once: two seeds of every lever
# would take 23 h of the AMX Xeon instead of 13 (an hour of training a run, plus 5 validations). The
# budgets are measured on the machine of the first call; a later machine trains the same steps.
RECIPE_CONFIGS := base,base@1,log-variance,log-radiance,batch-16,cosine,no-clip,patch-97,no-augmentation,batch-32
RECIPE_SECONDS ?= 3600
recipe: $(STAMP) native claims-records
	$(PY) -m reports.experiments --configs=$(RECIPE_CONFIGS) --seeds=0 --validationsPerRun=5 \
		--secondsPerConfig=$(RECIPE_SECONDS) $(EXPERIMENT_SET) --runsDir=runs/recipe \
		--output=docs/experiments/recipe $(EXPERIMENT_FLAGS)

# 32 variants of the random scene family (renderer/random_scenes.py, issue 27) at 16 spp, their
# colour, split, albedo, normal and depth layers as one PNG in docs/ (the scenes' XML files are in
# out/contact_sheet_random/scenes/).
.PHONY: contact-sheet-random
contact-sheet-random: $(STAMP) llvm
	$(PY) -m renderer dataset --outputDir=out/contact_sheet_random --families=random --variants=32 \
		--spp=16 --referenceSpp=64 --width=128 --height=96 --exposure=none
	$(PY) -m renderer contact-sheet --layers=default,diffuse,specular,albedo,normal,depth \
		--output=docs/contact_sheet_random.png out/contact_sheet_random/input/*.exr
